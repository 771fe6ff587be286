//! The gaze loss against host-computed values: a hand-worked example, a host reference built
//! from `actgaze_core::relevance_norm` on random inputs with missing views, the paper-literal case,
//! and where its gradient goes.

use actgaze_core::CandidateSet;
use actgaze_core::relevance_norm::{candidate_logsumexp, softmax, view_mass};
use actgaze_gaze::{
    GazeError, GazeLossConfig, GazeLossInput, GazeLossOutput, GazeTargets, SampledCandidates,
    candidate_distribution, candidate_scores,
};
use actgaze_vision::to_vec;
use burn::tensor::{Bool, Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const P: usize = 256;

fn logits_tensor(values: &[f32], batch: usize, device: &Device) -> Tensor<2> {
    Tensor::from_data(
        TensorData::new(values.to_vec(), [batch, values.len() / batch]),
        device,
    )
}

/// The loss with camera-mass weight `weight` on `input`.
fn loss(weight: f32, input: GazeLossInput) -> GazeLossOutput {
    GazeLossConfig::new()
        .with_camera_mass_weight(weight)
        .init()
        .expect("valid")
        .forward(input)
        .expect("loss")
}

/// The loss computed on the host from core's reference functions, per frame.
#[allow(clippy::too_many_arguments)]
fn host_loss(
    logits: &[f32],
    set: &CandidateSet,
    sampled: &[Vec<Vec<usize>>],
    q: &[f32],
    w: &[f32],
    valid: &[bool],
    weight: f64,
) -> Vec<(f64, f64)> {
    let views = sampled[0].len();
    let k = sampled[0][0].len();
    let n = views * P;
    (0..sampled.len())
        .map(|b| {
            let row = &logits[b * n..(b + 1) * n];
            let mut candidate = 0.0f64;
            for v in 0..views {
                if !valid[b * views + v] {
                    continue;
                }
                let view_logits = &row[v * P..(v + 1) * P];
                let scores: Vec<f32> = sampled[b][v]
                    .iter()
                    .map(|&id| candidate_logsumexp(view_logits, &set.as_slice()[id]))
                    .collect();
                let q_hat = softmax(&scores);
                let ce: f64 = (0..k)
                    .map(|j| q[(b * views + v) * k + j] as f64 * (q_hat[j] as f64).ln())
                    .sum();
                candidate -= w[b * views + v] as f64 * ce;
            }
            // g_hat: softmax over the valid views' patches only.
            let kept: Vec<f32> = (0..n)
                .map(|i| {
                    if valid[b * views + i / P] {
                        row[i]
                    } else {
                        -1e30
                    }
                })
                .collect();
            let mass = view_mass(&softmax(&kept));
            let camera: f64 = -(0..views)
                .filter(|&v| valid[b * views + v])
                .map(|v| w[b * views + v] as f64 * (mass[v] as f64).ln())
                .sum::<f64>();
            (candidate, candidate + weight * camera)
        })
        .collect()
}

#[test]
fn hand_worked_example() {
    let device = Device::flex();
    let set = CandidateSet::new(2, 2).expect("valid");
    // View 0: candidate 0 (patches 0, 1, 16, 17) at logit 0, candidate 1 (patches 2, 3, 18, 19)
    // at logit ln 3: scores ln 4 and ln 12, q_hat = (1/4, 3/4). View 1: all zero, q_hat = (1/2, 1/2).
    let mut logits = vec![0.0f32; 2 * P];
    for p in [2, 3, 18, 19] {
        logits[p] = 3.0f32.ln();
    }
    let sampled = SampledCandidates::new(&set, &[vec![vec![0, 1], vec![0, 63]]]).expect("valid");
    let targets =
        GazeTargets::new(1, 2, 2, vec![1.0, 0.0, 0.5, 0.5], vec![0.6, 0.4]).expect("valid");
    let out = loss(
        0.5,
        GazeLossInput::new(logits_tensor(&logits, 1, &device), &sampled, &targets).expect("shapes"),
    );
    let q_hat = to_vec(out.q_hat);
    for (got, want) in q_hat.iter().zip([0.25, 0.75, 0.5, 0.5]) {
        assert!((got - want).abs() < 1e-6, "{q_hat:?}");
    }
    // - (0.6 ln(1/4) + 0.4 ln(1/2)) = 1.6 ln 2
    let candidate = 1.6 * 2.0f64.ln();
    // view masses 264/520 and 256/520 (252 patches at e^0 plus 4 at e^{ln 3} in view 0)
    let camera = -(0.6 * (264.0f64 / 520.0).ln() + 0.4 * (256.0f64 / 520.0).ln());
    let got = |t: Tensor<1>| to_vec(t)[0] as f64;
    assert!((got(out.candidate_term) - candidate).abs() < 1e-5);
    assert!((got(out.camera_term) - camera).abs() < 1e-5);
    assert!((got(out.loss) - (candidate + 0.5 * camera)).abs() < 1e-5);
}

#[test]
fn the_entropy_floors_are_what_a_head_that_matches_its_targets_scores() {
    let device = Device::flex();
    let set = CandidateSet::new(2, 2).expect("valid");
    // By hand (the weights are f32, so to 1e-6): frame 0, w = (0.6, 0.4), q_0 = (1, 0) (entropy 0), q_1 = (1/2, 1/2) (ln 2);
    // frame 1, w = (1/2, 1/2), q_0 = q_1 = (1/4, 3/4).
    let h = |p: &[f64]| -> f64 { p.iter().filter(|&&x| x > 0.0).map(|x| -x * x.ln()).sum() };
    let targets = GazeTargets::new(
        2,
        2,
        2,
        vec![1.0, 0.0, 0.5, 0.5, 0.25, 0.75, 0.25, 0.75],
        vec![0.6, 0.4, 0.5, 0.5],
    )
    .expect("valid");
    let (candidate, camera) = targets.entropy_floors();
    let want_candidate = (0.4 * 2.0f64.ln() + h(&[0.25, 0.75])) / 2.0;
    let want_camera = (h(&[0.6, 0.4]) + 2.0f64.ln()) / 2.0;
    assert!((candidate - want_candidate).abs() < 1e-6, "{candidate}");
    assert!((camera - want_camera).abs() < 1e-6, "{camera}");

    // A head whose q_hat and view masses equal the targets scores exactly the floors: one
    // frame, view 0's candidates at logits giving q_hat = (1/4, 3/4) as in the hand-worked
    // example, view 1's the same, so both views have the same mass (w = (1/2, 1/2)).
    let mut logits = vec![0.0f32; 2 * P];
    for v in 0..2 {
        for p in [2, 3, 18, 19] {
            logits[v * P + p] = 3.0f32.ln();
        }
    }
    let sampled = SampledCandidates::new(&set, &[vec![vec![0, 1], vec![0, 1]]]).expect("valid");
    let one =
        GazeTargets::new(1, 2, 2, vec![0.25, 0.75, 0.25, 0.75], vec![0.5, 0.5]).expect("valid");
    let out = loss(
        1.0,
        GazeLossInput::new(logits_tensor(&logits, 1, &device), &sampled, &one).expect("shapes"),
    );
    let (floor_candidate, floor_camera) = one.entropy_floors();
    let got = |t: Tensor<1>| to_vec(t)[0] as f64;
    assert!((got(out.candidate_term) - floor_candidate).abs() < 1e-5);
    assert!((got(out.camera_term) - floor_camera).abs() < 1e-5);
    // Any other prediction scores above them (the hand-worked example's head on these targets).
    let other =
        GazeTargets::new(1, 2, 2, vec![0.25, 0.75, 0.25, 0.75], vec![0.9, 0.1]).expect("valid");
    let out = loss(
        1.0,
        GazeLossInput::new(logits_tensor(&logits, 1, &device), &sampled, &other).expect("shapes"),
    );
    let (_, floor_camera) = other.entropy_floors();
    assert!(got(out.camera_term) > floor_camera + 0.1);
}

#[test]
fn agrees_with_the_core_reference_on_random_inputs_with_missing_views() {
    let device = Device::flex();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for (block, stride, k) in [(2, 2, 2), (2, 1, 3), (3, 2, 4)] {
        let set = CandidateSet::new(block, stride).expect("valid");
        let (b, views) = (3, 3);
        let logits: Vec<f32> = (0..b * views * P)
            .map(|_| rng.random_range(-8.0..8.0))
            .collect();
        let sampled: Vec<Vec<Vec<usize>>> = (0..b)
            .map(|_| {
                (0..views)
                    .map(|_| set.sample(k, &mut rng).expect("k fits"))
                    .collect()
            })
            .collect();
        let valid = vec![true, true, true, true, false, true, false, false, true];
        let dist = |n: usize, rng: &mut ChaCha8Rng| -> Vec<f32> {
            let r: Vec<f32> = (0..n).map(|_| rng.random_range(0.0..1.0)).collect();
            let s: f32 = r.iter().sum();
            r.into_iter().map(|x| x / s).collect()
        };
        let q: Vec<f32> = (0..b * views).flat_map(|_| dist(k, &mut rng)).collect();
        // w: a distribution over the valid views of each frame.
        let w: Vec<f32> = (0..b)
            .flat_map(|f| {
                let raw: Vec<f32> = (0..views)
                    .map(|v| {
                        if valid[f * views + v] {
                            rng.random_range(0.1..1.0)
                        } else {
                            0.0
                        }
                    })
                    .collect();
                let s: f32 = raw.iter().sum();
                raw.into_iter().map(move |x| x / s)
            })
            .collect();
        let s = SampledCandidates::new(&set, &sampled).expect("valid");
        let t = GazeTargets::new(b, views, k, q.clone(), w.clone()).expect("valid");
        let mask =
            Tensor::<2, Bool>::from_data(TensorData::new(valid.clone(), [b, views]), &device);
        for weight in [0.0f32, 1.0, 2.5] {
            let out = loss(
                weight,
                GazeLossInput::new(logits_tensor(&logits, b, &device), &s, &t)
                    .expect("shapes")
                    .with_valid_views(mask.clone()),
            );
            let reference = host_loss(&logits, &set, &sampled, &q, &w, &valid, weight as f64);
            let per_sample = to_vec(out.per_sample);
            for (got, (_, want)) in per_sample.iter().zip(&reference) {
                assert!(
                    (*got as f64 - want).abs() < 1e-4 * want.abs().max(1.0),
                    "{got} vs {want}"
                );
            }
            let mean_candidate = reference.iter().map(|r| r.0).sum::<f64>() / b as f64;
            assert!((to_vec(out.candidate_term)[0] as f64 - mean_candidate).abs() < 1e-4);
        }
    }
}

#[test]
fn camera_mass_weight_zero_is_exactly_the_paper_term() {
    let device = Device::flex();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let set = CandidateSet::new(2, 2).expect("valid");
    let logits: Vec<f32> = (0..2 * 3 * P)
        .map(|_| rng.random_range(-3.0..3.0))
        .collect();
    let sampled: Vec<Vec<Vec<usize>>> = (0..2)
        .map(|_| {
            (0..3)
                .map(|_| set.sample(2, &mut rng).expect("fits"))
                .collect()
        })
        .collect();
    let s = SampledCandidates::new(&set, &sampled).expect("valid");
    let t = GazeTargets::new(
        2,
        3,
        2,
        vec![0.7, 0.3, 1.0, 0.0, 0.5, 0.5, 0.2, 0.8, 0.0, 1.0, 0.4, 0.6],
        vec![0.5, 0.3, 0.2, 0.1, 0.1, 0.8],
    )
    .expect("valid");
    let run = |weight: f32| {
        loss(
            weight,
            GazeLossInput::new(logits_tensor(&logits, 2, &device), &s, &t).expect("shapes"),
        )
    };
    let paper = run(0.0);
    let loss = to_vec(paper.loss.clone())[0];
    assert_eq!(loss, to_vec(paper.candidate_term.clone())[0]);
    // The same value, computed directly from the scores: - sum_v w_v sum_k q log softmax_k(s).
    let scores = candidate_scores(logits_tensor(&logits, 2, &device), s.patch_indices(&device))
        .expect("shapes");
    let q_hat = to_vec(candidate_distribution(scores));
    let (q, w) = (to_vec(t.q(&device)), to_vec(t.w(&device)));
    let direct: f32 = (0..2)
        .map(|b| {
            -(0..3)
                .map(|v| {
                    w[b * 3 + v]
                        * (0..2)
                            .map(|j| q[(b * 3 + v) * 2 + j] * q_hat[(b * 3 + v) * 2 + j].ln())
                            .sum::<f32>()
                })
                .sum::<f32>()
        })
        .sum::<f32>()
        / 2.0;
    assert!((loss - direct).abs() < 1e-5, "{loss} vs {direct}");
    // The camera term is still reported, and a positive weight adds it.
    let camera = to_vec(paper.camera_term)[0];
    assert!(camera > 0.0);
    let with = to_vec(run(2.0).loss)[0];
    assert!((with - (loss + 2.0 * camera)).abs() < 1e-5);
}

#[test]
fn paper_loss_gradient_reaches_only_the_sampled_patches() {
    let device = Device::flex().autodiff();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let set = CandidateSet::new(2, 2).expect("valid");
    let (b, views) = (2, 2);
    let host: Vec<f32> = (0..b * views * P)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let sampled = vec![
        vec![vec![3, 17], vec![60, 8]],
        vec![vec![0, 63], vec![22, 23]],
    ];
    let s = SampledCandidates::new(&set, &sampled).expect("valid");
    let t = GazeTargets::new(
        b,
        views,
        2,
        vec![1.0, 0.0, 0.3, 0.7, 0.9, 0.1, 0.0, 1.0],
        vec![0.5, 0.5, 0.7, 0.3],
    )
    .expect("valid");
    let mut in_sampled = vec![false; b * views * P];
    for (f, frame) in s.patch_indices_host().chunks(views * 2 * 4).enumerate() {
        for &p in frame {
            in_sampled[f * views * P + p as usize] = true;
        }
    }
    let grad_of = |weight: f32| -> Vec<f32> {
        let logits = logits_tensor(&host, b, &device).require_grad();
        let out = loss(
            weight,
            GazeLossInput::new(logits.clone(), &s, &t).expect("shapes"),
        );
        let grads = out.loss.backward();
        to_vec(
            logits
                .grad(&grads)
                .expect("logits are a leaf that requires grad"),
        )
    };
    let g = grad_of(0.0);
    for (i, (&gi, &sampled)) in g.iter().zip(&in_sampled).enumerate() {
        if sampled {
            assert!(gi != 0.0, "sampled patch {i} got no gradient");
        } else {
            assert_eq!(gi, 0.0, "unsampled patch {i} got gradient {gi}");
        }
    }
    // The camera-mass term does reach the other patches.
    let g = grad_of(1.0);
    assert!(g.iter().zip(&in_sampled).any(|(&gi, &s)| !s && gi != 0.0));
}

#[test]
fn targets_that_are_not_distributions_are_rejected() {
    assert!(matches!(
        GazeTargets::new(1, 2, 2, vec![0.5, 0.4, 0.5, 0.5], vec![0.5, 0.5]),
        Err(GazeError::Targets { what: "q", .. })
    ));
    assert!(matches!(
        GazeTargets::new(1, 2, 2, vec![1.0, 0.0, 0.5, 0.5], vec![1.5, -0.5]),
        Err(GazeError::Targets { what: "w", .. })
    ));
    assert!(matches!(
        GazeTargets::new(1, 2, 2, vec![1.0; 3], vec![0.5, 0.5]),
        Err(GazeError::Shape { .. })
    ));
    assert!(
        GazeLossConfig::new()
            .with_camera_mass_weight(-1.0)
            .init()
            .is_err()
    );
    // Samples and targets of different K do not combine.
    let device = Device::flex();
    let set = CandidateSet::new(2, 2).expect("valid");
    let s = SampledCandidates::new(&set, &[vec![vec![0, 1, 2]]]).expect("valid");
    let t = GazeTargets::new(1, 1, 2, vec![0.5, 0.5], vec![1.0]).expect("valid");
    assert!(GazeLossInput::new(Tensor::zeros([1, P], &device), &s, &t).is_err());
}
