//! A planted target: frames whose tokens carry a marker on one 2x2 block of one view, targets
//! that put all candidate relevance on that block and most camera weight on that view. A few
//! AdamW steps must make the head put its largest block mass on the marked block, on frames it
//! was trained on and on fresh ones.

use actgaze_core::{CandidateSet, PATCHES_PER_VIEW as P};
use actgaze_gaze::{
    GazeHead, GazeHeadConfig, GazeInput, GazeLossConfig, GazeLossInput, GazeTargets,
    SampledCandidates,
};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const VIEWS: usize = 2;
const D: usize = 8;
const CTX: usize = 4;

struct Frames {
    tokens: Vec<f32>,
    context: Vec<f32>,
    /// (view, candidate id) of the marked block of every frame.
    targets: Vec<(usize, usize)>,
}

fn frames(n: usize, set: &CandidateSet, rng: &mut ChaCha8Rng) -> Frames {
    let mut tokens: Vec<f32> = (0..n * VIEWS * P * D)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let context = (0..n * CTX).map(|_| rng.random_range(-1.0..1.0)).collect();
    let targets: Vec<(usize, usize)> = (0..n)
        .map(|_| (rng.random_range(0..VIEWS), rng.random_range(0..set.len())))
        .collect();
    for (f, &(view, id)) in targets.iter().enumerate() {
        for p in set.as_slice()[id].patches() {
            tokens[((f * VIEWS + view) * P + p) * D] = 3.0; // the marker: feature 0 set high
        }
    }
    Frames {
        tokens,
        context,
        targets,
    }
}

fn input(f: &Frames, device: &Device) -> GazeInput {
    let n = f.targets.len();
    GazeInput::new(
        Tensor::from_data(TensorData::new(f.tokens.clone(), [n, VIEWS * P, D]), device),
        Tensor::from_data(TensorData::new(f.context.clone(), [n, CTX]), device),
    )
}

/// The (view, candidate) with the largest block mass of `g_hat`, per frame.
fn argmax_blocks(
    head: &GazeHead,
    f: &Frames,
    set: &CandidateSet,
    device: &Device,
) -> Vec<(usize, usize)> {
    let g: Vec<f32> = head
        .forward(input(f, device))
        .expect("shapes")
        .g_hat
        .try_into_vec_as::<f32>()
        .expect("f32");
    g.chunks(VIEWS * P)
        .map(|row| {
            let mut best = (0, 0, f32::MIN);
            for v in 0..VIEWS {
                for (id, c) in set.as_slice().iter().enumerate() {
                    let mass: f32 = c.patches().map(|p| row[v * P + p]).sum();
                    if mass > best.2 {
                        best = (v, id, mass);
                    }
                }
            }
            (best.0, best.1)
        })
        .collect()
}

#[test]
fn adamw_on_a_planted_target_puts_the_largest_mass_on_it() {
    let device = Device::flex().autodiff();
    let set = CandidateSet::new(2, 2).expect("valid");
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let train = frames(8, &set, &mut rng);
    let fresh = frames(8, &set, &mut rng);
    let mut head = GazeHeadConfig::new(D, CTX, VIEWS)
        .with_hidden(32)
        .init(&device)
        .expect("valid");
    let before = argmax_blocks(&head, &train, &set, &device);
    assert!(
        before
            .iter()
            .zip(&train.targets)
            .filter(|(a, b)| a == b)
            .count()
            < 2,
        "untrained head already finds it"
    );
    let loss_fn = GazeLossConfig::new().init().expect("valid");
    let mut optim = AdamWConfig::new().init();
    let k = 2;
    let mut first_loss = None;
    let mut last_loss = 0.0;
    for _ in 0..150 {
        // K = 2 per view: in the target view the marked block and one other, with all relevance
        // on the marked one; in the other view two random blocks with uniform q (no response).
        let mut sampled = Vec::new();
        let (mut q, mut w) = (Vec::new(), Vec::new());
        for &(tv, tid) in &train.targets {
            let mut frame = Vec::new();
            for v in 0..VIEWS {
                if v == tv {
                    let other = loop {
                        let c = rng.random_range(0..set.len());
                        if c != tid {
                            break c;
                        }
                    };
                    let first = rng.random_bool(0.5);
                    frame.push(if first {
                        vec![tid, other]
                    } else {
                        vec![other, tid]
                    });
                    q.extend(if first { [1.0, 0.0] } else { [0.0, 1.0] });
                    w.push(0.9);
                } else {
                    frame.push(set.sample(k, &mut rng).expect("fits"));
                    q.extend([0.5, 0.5]);
                    w.push(0.1);
                }
            }
            sampled.push(frame);
        }
        let s = SampledCandidates::new(&set, &sampled).expect("valid");
        let t = GazeTargets::new(train.targets.len(), VIEWS, k, q, w).expect("valid");
        let out = head.forward(input(&train, &device)).expect("shapes");
        let loss = loss_fn
            .forward(GazeLossInput::new(out.logits, &s, &t).expect("shapes"))
            .expect("loss")
            .loss;
        last_loss = loss.clone().try_into_vec_as::<f32>().expect("f32")[0];
        first_loss.get_or_insert(last_loss);
        let grads = GradientsParams::from_grads(loss.backward(), &head);
        head = optim.step(1e-2, head, grads);
    }
    assert!(
        last_loss < 0.5 * first_loss.expect("ran"),
        "{first_loss:?} -> {last_loss}"
    );
    let after = argmax_blocks(&head, &train, &set, &device);
    assert_eq!(after, train.targets, "trained frames");
    let found = argmax_blocks(&head, &fresh, &set, &device)
        .iter()
        .zip(&fresh.targets)
        .filter(|(a, b)| a == b)
        .count();
    assert!(found >= 7, "only {found} of 8 fresh frames");
}
