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

use std::error::Error;
use std::path::{Path, PathBuf};
use std::time::Instant;

use actgaze_core::relevance_norm::{RelevanceNorm, relevance_to_distribution};
use actgaze_core::sgt::{MIN_PATCH_COVERAGE, boxes_to_patch_mask, chance_level, s_gt};
use actgaze_core::{Candidate, ExperimentConfig, MultiViewImage, PATCHES_PER_VIEW, PatchGrid};
use actgaze_gaze::{GazeHead, GazeInput, load_gaze_head};
use actgaze_policy::{FlowSample, Observation, PolicyNet, load_checkpoint, sample_noise};
use actgaze_train::data::{DemoData, FrameRef, TrainBatch, dataset_dir, ensure_dataset};
use actgaze_train::relevance::{InterventionSpec, estimate};
use actgaze_train::teacher::{pearson, score};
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

/// The example's result: any error of the libraries it calls.
type Result<T> = std::result::Result<T, Box<dyn Error>>;

/// Block responses `[frame][view][candidate id]`.
type Responses = Vec<Vec<Vec<f64>>>;

fn main() -> Result<()> {
    let args = Args::parse();
    if args.draws == 0 && args.gaze.is_none() {
        return Err("--draws 0 scores only the gaze head: name it with --gaze".into());
    }
    let setup = Setup::load(&args)?;
    let frames = setup.held_out_frames(args.frames);
    println!(
        "{} frames of {} (task {}), checkpoint {}, {} candidates per view, {} draws per half, \
         blur sigma {:.1} px",
        frames.len(),
        args.run.display(),
        setup.cfg.task,
        args.checkpoint,
        setup.candidates().len(),
        args.draws,
        setup.spec.sigma
    );

    let masks: Vec<Vec<bool>> = frames.iter().map(|&f| setup.mask(f)).collect();
    for name in &args.attention {
        let (maps, loss) = attention(&setup, &args.run, name, &frames)?;
        println!(
            "{name}: S_GT of attention {:.4} (chance {:.4}), held-out action loss {loss:.4}",
            s_gt(&maps, &masks)?,
            chance_level(&masks)?,
        );
    }

    let head = match &args.gaze {
        Some(name) => Some(load_head(&args.run, name, &setup.device)?),
        None => None,
    };
    let started = Instant::now();
    let estimates = estimate_dense(&setup, head.as_ref(), &frames)?;
    println!("estimated in {:.0} s", started.elapsed().as_secs_f64());

    if setup.spec.draws == 0 {
        report_head_only(&setup, &frames, &estimates.head_maps);
        return Ok(());
    }
    measure(&setup, &frames, &estimates).report(head.is_some());
    Ok(())
}

/// The run's config, demonstrations and policy, and the dense intervention spec: every
/// candidate block of every view (`K` = all of them), `--draws` flow draws per estimate.
struct Setup {
    /// The run's config.
    cfg: ExperimentConfig,
    /// The device everything runs on.
    device: Device,
    /// The run's demonstrations.
    data: DemoData,
    /// The policy of `--checkpoint`, whose relevance is estimated.
    net: PolicyNet,
    /// The dense intervention spec.
    spec: InterventionSpec,
    /// The patch grid of the run's images.
    grid: PatchGrid,
}

impl Setup {
    /// Loads the run of `args` and makes its intervention spec dense, with `--sigma-patches` in
    /// place of the config's blur when given.
    fn load(args: &Args) -> Result<Self> {
        let cfg = ExperimentConfig::load(&args.run.join("config.toml"))?;
        let device = Device::flex();
        let dataset = ensure_dataset(&cfg, cfg.task, &dataset_dir(&cfg, cfg.task))?;
        let data = DemoData::new(dataset, &cfg);
        let (net, _) = load_checkpoint(
            &args.run.join(format!("{}.safetensors", args.checkpoint)),
            &args.run.join(format!("{}.json", args.checkpoint)),
            &device,
        )?;
        let net = net.with_kernels(cfg.kernels);
        let mut gaze = cfg.gaze.clone();
        if let Some(s) = args.sigma_patches {
            gaze.blur_sigma_patches = s;
        }
        let side = cfg.sim.image_side;
        let mut spec = InterventionSpec::from_config(&gaze, side, data.mean_colour())?;
        spec.k = spec.candidates.len();
        spec.draws = args.draws;
        let grid = PatchGrid::new(side)?;
        Ok(Setup {
            cfg,
            device,
            data,
            net,
            spec,
            grid,
        })
    }

    /// The candidate blocks of a view.
    fn candidates(&self) -> &[Candidate] {
        self.spec.candidates.as_slice()
    }

    /// Which patches of frame `f` its ground-truth boxes cover, view after view.
    fn mask(&self, f: FrameRef) -> Vec<bool> {
        self.data.dataset.episodes[f.episode].gt_boxes[f.t]
            .iter()
            .flat_map(|b| boxes_to_patch_mask(b, self.grid, MIN_PATCH_COVERAGE))
            .collect()
    }

    /// Up to `n` held-out frames with something relevant in view: every fourth such frame of
    /// `4 n` validation frames.
    fn held_out_frames(&self, n: usize) -> Vec<FrameRef> {
        self.data
            .val_subset(4 * n)
            .into_iter()
            .filter(|&f| self.mask(f).iter().any(|&m| m))
            .step_by(4)
            .take(n)
            .collect()
    }
}

/// Policy `name`'s action-to-vision attention `alpha` on each of `frames` (averaged over the
/// denoising steps, fixed noise), and its held-out action loss (mean over the frames of four
/// flow draws each).
fn attention(
    setup: &Setup,
    run: &Path,
    name: &str,
    frames: &[FrameRef],
) -> Result<(Vec<Vec<f32>>, f64)> {
    let (policy, _) = load_checkpoint(
        &run.join(format!("{name}.safetensors")),
        &run.join(format!("{name}.json")),
        &setup.device,
    )?;
    let policy = policy.with_kernels(setup.cfg.kernels);
    let mut noise_rng = ChaCha8Rng::seed_from_u64(11);
    let mut flow_rng = ChaCha8Rng::seed_from_u64(13);
    let (mut maps, mut loss) = (Vec::with_capacity(frames.len()), 0.0f64);
    for group in frames.chunks(4) {
        let batch = setup.data.batch(group, &setup.device)?;
        let [b, h, a] = batch.actions.dims();
        let noise = burn::tensor::Tensor::<3>::from_data(
            burn::tensor::TensorData::new(sample_noise(b * h * a, &mut noise_rng), [b, h, a]),
            &setup.device,
        );
        let alpha = policy.sample(&batch.obs, noise)?.alpha;
        let [_, p] = alpha.dims();
        let alpha: Vec<f32> = alpha.try_into_vec_as::<f32>().expect("f32 map");
        maps.extend(alpha.chunks(p).map(<[f32]>::to_vec));
        for _ in 0..4 {
            let flow = FlowSample::draw(batch.actions.clone(), &setup.cfg.policy, &mut flow_rng)?;
            let l = policy.loss(&batch.obs, &flow)?.per_sample;
            let l: Vec<f32> = l.try_into_vec_as::<f32>().expect("f32 losses");
            loss += l.iter().map(|&x| f64::from(x)).sum::<f64>() / 4.0;
        }
    }
    Ok((maps, loss / frames.len() as f64))
}

/// The run's gaze head `name`.
fn load_head(run: &Path, name: &str, device: &Device) -> Result<GazeHead> {
    Ok(load_gaze_head(
        &run.join(format!("{name}.safetensors")),
        &run.join(format!("{name}.json")),
        device,
    )?
    .0)
}

/// What the dense estimate measured, frame by frame.
#[derive(Default)]
struct Estimates {
    /// The gaze head's patch distribution of each frame (none without a head).
    head_maps: Vec<Vec<f64>>,
    /// The block responses of each frame, `[half][view][candidate id]`.
    blocks: Vec<[Vec<Vec<f64>>; 2]>,
    /// The camera responses of each frame, `[half][view]`.
    cams: Vec<[Vec<f64>; 2]>,
}

/// The gaze head's maps on `frames`, four at a time, and (unless `--draws 0`) the dense
/// teacher's responses there, in two independent halves of `--draws` flow draws each.
fn estimate_dense(
    setup: &Setup,
    head: Option<&GazeHead>,
    frames: &[FrameRef],
) -> Result<Estimates> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut estimates = Estimates::default();
    for group in frames.chunks(4) {
        let batch = setup.data.batch(group, &setup.device)?;
        let images = setup.data.images(group)?;
        if let Some(head) = head {
            let maps = head_maps(&setup.net, head, &batch.obs)?;
            estimates.head_maps.extend(maps);
        }
        if setup.spec.draws == 0 {
            continue;
        }
        let (b0, c0) = dense_half(setup, &batch, &images, &mut rng)?;
        let (b1, c1) = dense_half(setup, &batch, &images, &mut rng)?;
        estimates
            .blocks
            .extend(b0.into_iter().zip(b1).map(|(h0, h1)| [h0, h1]));
        estimates
            .cams
            .extend(c0.into_iter().zip(c1).map(|(h0, h1)| [h0, h1]));
    }
    Ok(estimates)
}

/// The gaze head's patch distribution `g_hat` of each frame of `obs`, from the policy's vision
/// tokens and its prefix context.
fn head_maps(net: &PolicyNet, head: &GazeHead, obs: &Observation) -> Result<Vec<Vec<f64>>> {
    let tokens = net.encode_vision(obs.images.clone())?;
    let context = net
        .prefix_from_tokens(&obs.with_tokens(tokens.clone()))?
        .context();
    let g = head.forward(GazeInput::new(tokens, context))?.g_hat;
    let [_, p] = g.dims();
    let g: Vec<f32> = g.try_into_vec_as::<f32>().expect("f32 map");
    Ok(g.chunks(p)
        .map(|r| r.iter().map(|&x| x as f64).collect())
        .collect())
}

/// One half of the dense estimate on `batch`: its block responses, placed by candidate id, and
/// its camera responses `[frame][view]`.
fn dense_half(
    setup: &Setup,
    batch: &TrainBatch,
    images: &[MultiViewImage],
    rng: &mut ChaCha8Rng,
) -> Result<(Responses, Vec<Vec<f64>>)> {
    let flows = (0..setup.spec.draws)
        .map(|_| FlowSample::draw(batch.actions.clone(), &setup.cfg.policy, rng))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let r = estimate(&setup.net, &batch.obs, images, &flows, &setup.spec, rng)?;
    let (views, n_cand) = (setup.net.views(), setup.candidates().len());
    let mut per_frame = vec![vec![vec![0.0f64; n_cand]; views]; batch.frames.len()];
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
    Ok((per_frame, view_r))
}

/// The config's normalization of responses into a distribution, as Stage II's targets.
fn distribution(r: &[f64], norm: RelevanceNorm) -> Vec<f64> {
    let r: Vec<f32> = r.iter().map(|&x| x as f32).collect();
    relevance_to_distribution(&r, norm)
        .into_iter()
        .map(f64::from)
        .collect()
}

/// A patch map over all views: view `v`'s map `inner(v)` times its camera weight `cam[v]`.
fn join(cam: &[f64], inner: impl Fn(usize) -> Vec<f64>) -> Vec<f64> {
    (0..cam.len())
        .flat_map(|v| inner(v).into_iter().map(move |x| x * cam[v]))
        .collect()
}

/// Spreads a within-view candidate distribution over the view's patches.
struct Spread<'a> {
    /// The candidate blocks.
    candidates: &'a [Candidate],
    /// How many candidates cover each patch of a view.
    cover: Vec<usize>,
}

impl<'a> Spread<'a> {
    /// The spread of `candidates`.
    fn new(candidates: &'a [Candidate]) -> Self {
        let mut cover = vec![0usize; PATCHES_PER_VIEW];
        for c in candidates {
            for p in c.patches() {
                cover[p] += 1;
            }
        }
        Spread { candidates, cover }
    }

    /// The patch distribution of candidate distribution `q`: each candidate's mass shared by
    /// its patches, each patch's share divided by the candidates covering it, renormalized.
    fn patches(&self, q: &[f64]) -> Vec<f64> {
        let mut m = vec![0.0f64; PATCHES_PER_VIEW];
        for (c, &qc) in self.candidates.iter().zip(q) {
            let n = c.patches().count() as f64;
            for p in c.patches() {
                m[p] += qc / n / self.cover[p].max(1) as f64;
            }
        }
        let s: f64 = m.iter().sum();
        m.iter().map(|x| x / s.max(1e-30)).collect()
    }
}

/// `--draws 0`: prints the gaze head's S_GT on `frames`, and chance.
fn report_head_only(setup: &Setup, frames: &[FrameRef], head_maps: &[Vec<f64>]) {
    let (mut s_head, mut chance) = (0.0, 0.0);
    for (i, &f) in frames.iter().enumerate() {
        let mask = setup.mask(f);
        s_head += score(&head_maps[i], &mask) / frames.len() as f64;
        chance += mask.iter().filter(|&&m| m).count() as f64 / mask.len() as f64;
    }
    println!(
        "S_GT  gaze head {s_head:.4}, chance {:.4}",
        chance / frames.len() as f64
    );
}

/// The dense teacher's measurements, averaged over the frames.
struct Measurements {
    /// S_GT of the dense teacher map `w_v * q_v`.
    full: f64,
    /// S_GT of the within-view map with uniform camera weights.
    within: f64,
    /// S_GT of the camera weights with a uniform within-view map.
    cam: f64,
    /// S_GT of the within-view map under the ground truth's own camera split.
    gt_cam: f64,
    /// S_GT of the gaze head (0 without one).
    head: f64,
    /// Chance: the share of relevant patches.
    chance: f64,
    /// The teacher's mean camera weight `w` of each view.
    w_mean: Vec<f64>,
    /// The ground truth's mean share of relevant patches in each view.
    gt_mean: Vec<f64>,
    /// Every block response of the first half, and of the second in the same order.
    halves: [Vec<f64>; 2],
    /// Blocks whose mean response over the halves is positive.
    positive: usize,
    /// All blocks.
    total: usize,
    /// Unordered candidate pairs of a view, as K = 2 draws them.
    pairs: usize,
    /// Pairs holding exactly one relevant block.
    pairs_relevant: usize,
    /// Pairs holding exactly one relevant block where the teacher ranks it first.
    pairs_right: usize,
}

/// The measurements on `frames` of the dense estimate's two halves.
fn measure(setup: &Setup, frames: &[FrameRef], estimates: &Estimates) -> Measurements {
    let views = setup.net.views();
    let n_cand = setup.candidates().len();
    let spread = Spread::new(setup.candidates());
    let mut m = Measurements {
        full: 0.0,
        within: 0.0,
        cam: 0.0,
        gt_cam: 0.0,
        head: 0.0,
        chance: 0.0,
        w_mean: vec![0.0; views],
        gt_mean: vec![0.0; views],
        halves: [Vec::new(), Vec::new()],
        positive: 0,
        total: 0,
        pairs: 0,
        pairs_relevant: 0,
        pairs_right: 0,
    };
    let n = frames.len() as f64;
    for (i, &f) in frames.iter().enumerate() {
        let mask = setup.mask(f);
        if let Some(g) = estimates.head_maps.get(i) {
            m.head += score(g, &mask) / n;
        }
        let [b0, b1] = &estimates.blocks[i];
        let [c0, c1] = &estimates.cams[i];
        let avg_blocks: Vec<Vec<f64>> = (0..views)
            .map(|v| (0..n_cand).map(|c| 0.5 * (b0[v][c] + b1[v][c])).collect())
            .collect();
        let avg_cam: Vec<f64> = (0..views).map(|v| 0.5 * (c0[v] + c1[v])).collect();
        m.add_maps(&spread, setup.spec.norm, (&avg_blocks, &avg_cam), &mask, n);
        m.add_blocks(setup.candidates(), &estimates.blocks[i], &avg_blocks, &mask);
    }
    m
}

impl Measurements {
    /// Adds one frame's S_GT of the teacher map and of its halves, chance, and its camera
    /// weights, from its mean block and camera responses; `n` is the number of frames.
    fn add_maps(
        &mut self,
        spread: &Spread<'_>,
        norm: RelevanceNorm,
        (avg_blocks, avg_cam): (&[Vec<f64>], &[f64]),
        mask: &[bool],
        n: f64,
    ) {
        let views = avg_cam.len();
        let w = distribution(avg_cam, norm);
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
        let within: Vec<Vec<f64>> = avg_blocks
            .iter()
            .map(|r| spread.patches(&distribution(r, norm)))
            .collect();
        let uniform_cam = vec![1.0 / views as f64; views];
        let flat = |_: usize| vec![1.0 / PATCHES_PER_VIEW as f64; PATCHES_PER_VIEW];
        self.full += score(&join(&w, |v| within[v].clone()), mask) / n;
        self.within += score(&join(&uniform_cam, |v| within[v].clone()), mask) / n;
        self.cam += score(&join(&w, flat), mask) / n;
        self.gt_cam += score(&join(&gt_w, |v| within[v].clone()), mask) / n;
        self.chance += gt_total / mask.len() as f64 / n;
        for v in 0..views {
            self.w_mean[v] += w[v] / n;
            self.gt_mean[v] += gt_w[v] / n;
        }
    }

    /// Adds one frame's block responses, `[half][view][candidate id]`, to the split-half
    /// correlation, the positive share and the K = 2 pairs.
    fn add_blocks(
        &mut self,
        candidates: &[Candidate],
        halves: &[Vec<Vec<f64>>; 2],
        avg_blocks: &[Vec<f64>],
        mask: &[bool],
    ) {
        for (v, avg) in avg_blocks.iter().enumerate() {
            let relevant: Vec<bool> = candidates
                .iter()
                .map(|c| c.patches().any(|p| mask[v * PATCHES_PER_VIEW + p]))
                .collect();
            for (c, &r) in avg.iter().enumerate() {
                self.halves[0].push(halves[0][v][c]);
                self.halves[1].push(halves[1][v][c]);
                self.positive += usize::from(r > 0.0);
                self.total += 1;
            }
            self.add_pairs(&relevant, avg);
        }
    }

    /// Adds every unordered pair of a view's candidates, as K = 2 draws them: whether it holds
    /// exactly one relevant block, and whether the mean responses `avg` rank that one first.
    fn add_pairs(&mut self, relevant: &[bool], avg: &[f64]) {
        for a in 0..avg.len() {
            for b in a + 1..avg.len() {
                self.pairs += 1;
                if relevant[a] != relevant[b] {
                    self.pairs_relevant += 1;
                    let (rel, irr) = if relevant[a] { (a, b) } else { (b, a) };
                    self.pairs_right += usize::from(avg[rel] > avg[irr]);
                }
            }
        }
    }

    /// Prints the measurements (the gaze head's S_GT when `head`).
    fn report(&self, head: bool) {
        println!("S_GT  dense teacher w*q      {:.4}", self.full);
        println!("      within-view, uniform w {:.4}", self.within);
        println!("      camera w, uniform q    {:.4}", self.cam);
        println!("      within-view, true w    {:.4}", self.gt_cam);
        if head {
            println!("      gaze head              {:.4}", self.head);
        }
        println!("      chance                 {:.4}", self.chance);
        println!("camera weight w (teacher)     {:.3?}", self.w_mean);
        println!("relevant mass per view (true) {:.3?}", self.gt_mean);
        println!(
            "block responses: split-half correlation {:.3}, positive {:.1} %",
            pearson(&self.halves[0], &self.halves[1]),
            100.0 * self.positive as f64 / self.total.max(1) as f64
        );
        println!(
            "K = 2 pairs: {:.1} % hold exactly one relevant block; the teacher ranks it first in \
             {:.1} %",
            100.0 * self.pairs_relevant as f64 / self.pairs.max(1) as f64,
            100.0 * self.pairs_right as f64 / self.pairs_relevant.max(1) as f64
        );
    }
}
