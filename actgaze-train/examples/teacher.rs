//! How much the Stage II teacher knows: the counterfactual relevance of a trained policy,
//! estimated densely (every candidate block of every view, not K sampled ones) on held-out
//! demonstration frames, scored against the simulator's ground-truth boxes with S_GT.
//!
//! ```text
//! cargo run --release -p actgaze-train --example teacher -- --run runs/quick-straw \
//!     [--checkpoint stage1] [--gaze gaze] [--attention stage1,stage3] [--frames 32] \
//!     [--draws 2] [--sigma-patches X]
//! ```
//!
//! It prints, over the frames:
//! - S_GT of the dense teacher map `w_v * q_v` (camera weights times the within-view
//!   distribution, spread over each block's patches), of its two halves alone (within-view with
//!   uniform camera weights, camera weights with a uniform within-view map), and of the
//!   within-view map under the ground truth's own camera split, with chance beside them;
//! - the teacher's mean camera weights against the ground truth's mean mass per view;
//! - the split-half reliability of the block responses (the correlation of two independent
//!   estimates, each of `--draws` flow draws), and the share of blocks with a positive
//!   response;
//! - for the within-view term of Stage II (K = 2 candidates drawn uniformly): how often a
//!   random pair holds a relevant block, and how often the teacher then ranks it first.
//!
//! With `--gaze NAME` the run's trained gaze head is scored on the same frames (`--draws 0`:
//! only the head). With `--attention stage1,base,stage3` those policies' action-to-vision
//! attention `alpha` (averaged over the denoising steps, fixed noise) is scored there too, and
//! their held-out action loss is printed beside it: a way to compare Stage III settings without
//! touching the evaluation seeds.
//!
//! If the dense teacher is at chance, no gaze head can learn from it, whatever K or its steps.

use std::path::PathBuf;

use actgaze_core::relevance_norm::relevance_to_distribution;
use actgaze_core::sgt::{MIN_PATCH_COVERAGE, boxes_to_patch_mask, chance_level, s_gt};
use actgaze_core::{ExperimentConfig, PATCHES_PER_VIEW, PatchGrid};
use actgaze_gaze::{GazeInput, load_gaze_head};
use actgaze_policy::{FlowSample, load_checkpoint, sample_noise};
use actgaze_train::data::{DemoData, FrameRef, dataset_dir, ensure_dataset};
use actgaze_train::relevance::{InterventionSpec, estimate};
use actgaze_train::teacher::pearson;
use burn::tensor::Device;
use clap::Parser;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// The Stage II teacher of a trained policy, estimated densely on held-out frames and scored
/// against the simulator's ground-truth boxes with S_GT.
#[derive(Debug, Parser)]
struct Args {
    /// The run directory.
    #[arg(long, default_value = "runs/quick-straw")]
    run: PathBuf,
    /// The policy checkpoint whose relevance is estimated.
    #[arg(long, default_value = "stage1")]
    checkpoint: String,
    /// A gaze head of the run, scored on the same frames.
    #[arg(long, value_name = "NAME")]
    gaze: Option<String>,
    /// Policy checkpoints whose attention `alpha` and held-out action loss are scored, comma
    /// separated (`stage1,base,stage3`).
    #[arg(long, value_name = "NAMES", value_delimiter = ',')]
    attention: Vec<String>,
    /// Held-out frames scored.
    #[arg(long, default_value_t = 32)]
    frames: usize,
    /// Flow draws per half of the split-half estimate (0: only the gaze head).
    #[arg(long, default_value_t = 2)]
    draws: usize,
    /// Blur sigma in patches, in place of the config's `gaze.blur_sigma_patches`.
    #[arg(long, value_name = "X")]
    sigma_patches: Option<f32>,
}

/// Block responses `[frame][view][candidate id]`.
type Responses = Vec<Vec<Vec<f64>>>;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args = Args::parse();
    let cfg = ExperimentConfig::load(&args.run.join("config.toml"))?;
    let device = Device::flex();
    let dataset = ensure_dataset(&cfg, cfg.task, &dataset_dir(&cfg, cfg.task))?;
    let data = DemoData::new(dataset, &cfg);
    let (net, _) = load_checkpoint(
        &args.run.join(format!("{}.safetensors", args.checkpoint)),
        &args.run.join(format!("{}.json", args.checkpoint)),
        &device,
    )?;
    let mut gaze = cfg.gaze.clone();
    if let Some(s) = args.sigma_patches {
        gaze.blur_sigma_patches = s;
    }
    let side = cfg.sim.image_side;
    let mut spec = InterventionSpec::from_config(&gaze, side, data.mean_colour())?;
    let n_cand = spec.candidates.len();
    spec.k = n_cand;
    spec.draws = args.draws;
    let grid = PatchGrid::new(side)?;
    let views = net.views();

    // Held-out frames with something relevant in view.
    let mask_of = |f: FrameRef| -> Vec<bool> {
        data.dataset.episodes[f.episode].gt_boxes[f.t]
            .iter()
            .flat_map(|b| boxes_to_patch_mask(b, grid, MIN_PATCH_COVERAGE))
            .collect()
    };
    let frames: Vec<FrameRef> = data
        .val_subset(4 * args.frames)
        .into_iter()
        .filter(|&f| mask_of(f).iter().any(|&m| m))
        .step_by(4)
        .take(args.frames)
        .collect();
    println!(
        "{} frames of {} (task {}), checkpoint {}, {n_cand} candidates per view, {} draws per half, \
         blur sigma {:.1} px",
        frames.len(),
        args.run.display(),
        cfg.task,
        args.checkpoint,
        args.draws,
        spec.sigma
    );

    let masks: Vec<Vec<bool>> = frames.iter().map(|&f| mask_of(f)).collect();
    for name in &args.attention {
        let (policy, _) = load_checkpoint(
            &args.run.join(format!("{name}.safetensors")),
            &args.run.join(format!("{name}.json")),
            &device,
        )?;
        let mut noise_rng = ChaCha8Rng::seed_from_u64(11);
        let mut flow_rng = ChaCha8Rng::seed_from_u64(13);
        let (mut maps, mut loss) = (Vec::with_capacity(frames.len()), 0.0f64);
        for group in frames.chunks(4) {
            let batch = data.batch(group, &device)?;
            let [b, h, a] = batch.actions.dims();
            let noise = burn::tensor::Tensor::<3>::from_data(
                burn::tensor::TensorData::new(sample_noise(b * h * a, &mut noise_rng), [b, h, a]),
                &device,
            );
            let alpha = policy.sample(&batch.obs, noise)?.alpha;
            let [_, p] = alpha.dims();
            let alpha: Vec<f32> = alpha.try_into_vec_as::<f32>().expect("f32 map");
            maps.extend(alpha.chunks(p).map(<[f32]>::to_vec));
            for _ in 0..4 {
                let flow = FlowSample::draw(batch.actions.clone(), &cfg.policy, &mut flow_rng)?;
                let l = policy.loss(&batch.obs, &flow)?.per_sample;
                let l: Vec<f32> = l.try_into_vec_as::<f32>().expect("f32 losses");
                loss += l.iter().map(|&x| f64::from(x)).sum::<f64>() / 4.0;
            }
        }
        println!(
            "{name}: S_GT of attention {:.4} (chance {:.4}), held-out action loss {:.4}",
            s_gt(&maps, &masks)?,
            chance_level(&masks)?,
            loss / frames.len() as f64
        );
    }

    let mut rng = ChaCha8Rng::seed_from_u64(7);
    // Per frame: r[half][view][candidate id], r_view[half][view], mask.
    let mut head_maps: Vec<Vec<f64>> = Vec::new();
    let head = match &args.gaze {
        Some(name) => Some(
            load_gaze_head(
                &args.run.join(format!("{name}.safetensors")),
                &args.run.join(format!("{name}.json")),
                &device,
            )?
            .0,
        ),
        None => None,
    };
    let mut blocks: Vec<[Vec<Vec<f64>>; 2]> = Vec::new();
    let mut cams: Vec<[Vec<f64>; 2]> = Vec::new();
    let started = std::time::Instant::now();
    for group in frames.chunks(4) {
        let batch = data.batch(group, &device)?;
        let images = data.images(group)?;
        if let Some(head) = &head {
            let tokens = net.encode_vision(batch.obs.images.clone())?;
            let context = net
                .prefix_from_tokens(&batch.obs.with_tokens(tokens.clone()))?
                .context();
            let g = head.forward(GazeInput::new(tokens, context))?.g_hat;
            let [_, p] = g.dims();
            let g: Vec<f32> = g.try_into_vec_as::<f32>().expect("f32 map");
            head_maps.extend(g.chunks(p).map(|r| r.iter().map(|&x| x as f64).collect()));
        }
        if spec.draws == 0 {
            continue;
        }
        let mut halves: Vec<(Responses, Vec<Vec<f64>>)> = Vec::new();
        for _ in 0..2 {
            let flows = (0..spec.draws)
                .map(|_| FlowSample::draw(batch.actions.clone(), &cfg.policy, &mut rng))
                .collect::<Result<Vec<_>, _>>()?;
            let r = estimate(&net, &batch.obs, &images, &flows, &spec, &mut rng)?;
            let mut per_frame = vec![vec![vec![0.0f64; n_cand]; views]; group.len()];
            for (i, frame) in r.sampled.iter().enumerate() {
                for (v, ids) in frame.iter().enumerate() {
                    for (k, &id) in ids.iter().enumerate() {
                        per_frame[i][v][id] = r.r_block[i][v][k] as f64;
                    }
                }
            }
            let view_r = r
                .r_view
                .iter()
                .map(|row| row.iter().map(|&x| x as f64).collect())
                .collect();
            halves.push((per_frame, view_r));
        }
        let (b1, c1) = halves.pop().expect("two halves");
        let (b0, c0) = halves.pop().expect("two halves");
        for i in 0..group.len() {
            blocks.push([b0[i].clone(), b1[i].clone()]);
            cams.push([c0[i].clone(), c1[i].clone()]);
        }
    }
    println!("estimated in {:.0} s", started.elapsed().as_secs_f64());

    let cands = spec.candidates.as_slice();
    // The config's normalization of responses into a distribution, as Stage II's targets.
    let relu_dist = |r: &[f64]| -> Vec<f64> {
        let r: Vec<f32> = r.iter().map(|&x| x as f32).collect();
        relevance_to_distribution(&r, spec.norm)
            .into_iter()
            .map(f64::from)
            .collect()
    };
    // How many candidates cover each patch of a view.
    let mut cover = vec![0usize; PATCHES_PER_VIEW];
    for c in cands {
        for p in c.patches() {
            cover[p] += 1;
        }
    }
    // Spread a within-view candidate distribution over the view's patches.
    let spread = |q: &[f64]| -> Vec<f64> {
        let mut m = vec![0.0f64; PATCHES_PER_VIEW];
        for (c, &qc) in cands.iter().zip(q) {
            let n = c.patches().count() as f64;
            for p in c.patches() {
                m[p] += qc / n / cover[p].max(1) as f64;
            }
        }
        let s: f64 = m.iter().sum();
        m.iter().map(|x| x / s.max(1e-30)).collect()
    };
    let score = |map: &[f64], mask: &[bool]| -> f64 {
        map.iter()
            .zip(mask)
            .filter(|(_, m)| **m)
            .map(|(z, _)| z)
            .sum()
    };
    let (mut s_full, mut s_within, mut s_cam, mut s_gtcam, mut chance) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let mut s_head = 0.0;
    if spec.draws == 0 {
        // Only the head: score it and stop.
        let mut chance = 0.0;
        for (i, &f) in frames.iter().enumerate() {
            let mask = mask_of(f);
            s_head += score(&head_maps[i], &mask) / frames.len() as f64;
            chance += mask.iter().filter(|&&m| m).count() as f64 / mask.len() as f64;
        }
        println!(
            "S_GT  gaze head {s_head:.4}, chance {:.4}",
            chance / frames.len() as f64
        );
        return Ok(());
    }
    let mut w_mean = vec![0.0f64; views];
    let mut gt_mean = vec![0.0f64; views];
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    let (mut positive, mut total) = (0usize, 0usize);
    let (mut pairs, mut pairs_relevant, mut pairs_right) = (0usize, 0usize, 0usize);
    let n = frames.len() as f64;
    for (i, &f) in frames.iter().enumerate() {
        let mask = mask_of(f);
        if let Some(g) = head_maps.get(i) {
            s_head += score(g, &mask) / n;
        }
        let avg_blocks: Vec<Vec<f64>> = (0..views)
            .map(|v| {
                (0..n_cand)
                    .map(|c| 0.5 * (blocks[i][0][v][c] + blocks[i][1][v][c]))
                    .collect()
            })
            .collect();
        let avg_cam: Vec<f64> = (0..views)
            .map(|v| 0.5 * (cams[i][0][v] + cams[i][1][v]))
            .collect();
        let w = relu_dist(&avg_cam);
        let gt_mass: Vec<f64> = (0..views)
            .map(|v| {
                mask[v * PATCHES_PER_VIEW..(v + 1) * PATCHES_PER_VIEW]
                    .iter()
                    .filter(|&&m| m)
                    .count() as f64
            })
            .collect();
        let gt_total: f64 = gt_mass.iter().sum();
        let gt_w: Vec<f64> = gt_mass.iter().map(|m| m / gt_total).collect();
        let within: Vec<Vec<f64>> = avg_blocks.iter().map(|r| spread(&relu_dist(r))).collect();
        let join = |cam: &[f64], inner: &dyn Fn(usize) -> Vec<f64>| -> Vec<f64> {
            (0..views)
                .flat_map(|v| inner(v).into_iter().map(move |x| x * cam[v]))
                .collect()
        };
        let uniform_cam = vec![1.0 / views as f64; views];
        let flat = |_: usize| vec![1.0 / PATCHES_PER_VIEW as f64; PATCHES_PER_VIEW];
        s_full += score(&join(&w, &|v| within[v].clone()), &mask) / n;
        s_within += score(&join(&uniform_cam, &|v| within[v].clone()), &mask) / n;
        s_cam += score(&join(&w, &flat), &mask) / n;
        s_gtcam += score(&join(&gt_w, &|v| within[v].clone()), &mask) / n;
        chance += gt_total / mask.len() as f64 / n;
        for v in 0..views {
            w_mean[v] += w[v] / n;
            gt_mean[v] += gt_w[v] / n;
            let relevant: Vec<bool> = cands
                .iter()
                .map(|c| c.patches().any(|p| mask[v * PATCHES_PER_VIEW + p]))
                .collect();
            for c in 0..n_cand {
                xs.push(blocks[i][0][v][c]);
                ys.push(blocks[i][1][v][c]);
                positive += usize::from(avg_blocks[v][c] > 0.0);
                total += 1;
            }
            // Every unordered pair of candidates, as K = 2 draws them.
            for a in 0..n_cand {
                for b in a + 1..n_cand {
                    pairs += 1;
                    if relevant[a] != relevant[b] {
                        pairs_relevant += 1;
                        let (rel, irr) = if relevant[a] { (a, b) } else { (b, a) };
                        pairs_right += usize::from(avg_blocks[v][rel] > avg_blocks[v][irr]);
                    }
                }
            }
        }
    }
    println!("S_GT  dense teacher w*q      {s_full:.4}");
    println!("      within-view, uniform w {s_within:.4}");
    println!("      camera w, uniform q    {s_cam:.4}");
    println!("      within-view, true w    {s_gtcam:.4}");
    if head.is_some() {
        println!("      gaze head              {s_head:.4}");
    }
    println!("      chance                 {chance:.4}");
    println!("camera weight w (teacher)     {w_mean:.3?}");
    println!("relevant mass per view (true) {gt_mean:.3?}");
    println!(
        "block responses: split-half correlation {:.3}, positive {:.1} %",
        pearson(&xs, &ys),
        100.0 * positive as f64 / total.max(1) as f64
    );
    println!(
        "K = 2 pairs: {:.1} % hold exactly one relevant block; the teacher ranks it first in {:.1} %",
        100.0 * pairs_relevant as f64 / pairs.max(1) as f64,
        100.0 * pairs_right as f64 / pairs_relevant.max(1) as f64
    );
    Ok(())
}
