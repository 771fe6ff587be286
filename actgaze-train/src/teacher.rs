//! The teacher's ceiling: how much Stage II's targets know about where to look, measured per run
//! on held-out S_GT frames and written to `teacher.json` beside the checkpoints (the report puts
//! it under `s_gt`).
//!
//! The gaze head can only learn what its targets hold. On the S_GT frames of the report's
//! episodes (held-out expert episodes, the clean condition, the ground truth of the simulator),
//! with the frozen Stage I policy Stage II reads:
//! - `dense`: S_GT (eq. 5) of the dense teacher map `w_v * q_v` (the paper's camera weights
//!   times the within-view distribution, normalized as the text around eq. 3 describes), every
//!   candidate block of every view intervened on, each block's mass spread over its patches: the
//!   best a gaze head can do with these targets;
//! - `sampled`: S_GT of the targets Stage II actually trains on: `K` sampled blocks per view and
//!   `M` flow draws, the mass on the sampled blocks only;
//! - `sampled_holds_relevant`: the share of views with something relevant in them whose `K`
//!   sampled blocks held at least one relevant block;
//! - `split_half`: the correlation of the dense block responses of two independent estimates
//!   (`M / 2` draws each): how reproducible the responses are;
//! - `dense_by_estimator`: `dense` under both response estimators
//!   ([`RelevanceEstimator`]), so the choice of `[gaze] estimator` can be read off every run.

use std::time::Instant;

use actgaze_core::config::{ExperimentConfig, RelevanceEstimator};
use actgaze_core::relevance_norm::relevance_to_distribution;
use actgaze_core::{Condition, MultiViewImage, PATCHES_PER_VIEW, PatchGrid};
use actgaze_policy::{FlowSample, Frame, PolicyNet, build_observation};
use actgaze_sim::EpisodeRecord;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::context::TrainContext;
use crate::error::Result;
use crate::relevance::{InterventionSpec, Relevance, estimate};

pub use actgaze_core::teacher::{TEACHER_FILE, TeacherCeiling};

/// Frames estimated together.
const GROUP: usize = 4;

/// One held-out frame with its ground truth and action chunk.
struct TeacherFrame<'a> {
    ep: &'a EpisodeRecord,
    t: usize,
    mask: Vec<bool>,
}

/// The held-out frames: the report's S_GT rule (`per_episode` frames spread evenly over each
/// episode, those with nothing relevant in any view dropped), then at most `max` of them spread
/// evenly.
fn frames<'a>(
    episodes: &'a [EpisodeRecord],
    side: usize,
    per_episode: usize,
    max: usize,
) -> Result<Vec<TeacherFrame<'a>>> {
    let grid = PatchGrid::new(side)?;
    let mut all = Vec::new();
    for ep in episodes {
        for (t, mask) in ep.sgt_frames(per_episode, grid) {
            all.push(TeacherFrame { ep, t, mask });
        }
    }
    let len = all.len();
    if len <= max {
        return Ok(all);
    }
    let keep: Vec<usize> = (0..max).map(|i| i * len / max).collect();
    Ok(all
        .into_iter()
        .enumerate()
        .filter(|(i, _)| keep.binary_search(i).is_ok())
        .map(|(_, f)| f)
        .collect())
}

/// The Pearson correlation of `a` and `b` (0 when either is constant).
pub fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().max(1) as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let cov: f64 = a.iter().zip(b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = a.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = b.iter().map(|y| (y - mb).powi(2)).sum();
    cov / (va * vb).sqrt().max(1e-30)
}

/// A map's mass on the relevant patches of `mask` (one frame's S_GT term, eq. 5, for a map
/// that sums to 1).
pub fn score(map: &[f64], mask: &[bool]) -> f64 {
    map.iter()
        .zip(mask)
        .filter(|(_, m)| **m)
        .map(|(z, _)| z)
        .sum()
}

/// The joint map `w_v * inner_v` over the views' patches.
fn join(w: &[f64], inner: &[Vec<f64>]) -> Vec<f64> {
    w.iter()
        .zip(inner)
        .flat_map(|(&wv, m)| m.iter().map(move |x| x * wv))
        .collect()
}

/// The measurement, on the frozen policy `net` of a run whose config is `cfg`.
struct Measure<'a> {
    net: &'a PolicyNet,
    cfg: &'a ExperimentConfig,
    ctx: &'a TrainContext,
    device: Device,
}

impl Measure<'_> {
    /// The observation, host images and action targets of `group`.
    fn batch(
        &self,
        group: &[TeacherFrame<'_>],
    ) -> Result<(actgaze_policy::Observation, Vec<MultiViewImage>, Tensor<3>)> {
        let side = self.cfg.sim.image_side;
        let images: Vec<MultiViewImage> = group
            .iter()
            .map(|f| f.ep.frame_image(f.t, side))
            .collect::<std::result::Result<_, _>>()?;
        let host: Vec<Frame<'_>> = group
            .iter()
            .zip(&images)
            .map(|(f, img)| Frame {
                images: img,
                state: &f.ep.states[f.t],
                instruction: &f.ep.instruction,
            })
            .collect();
        let data = &self.ctx.data;
        let obs = build_observation(&host, &data.tokenizer, &data.norm.state, &self.device)?;
        let actions: Vec<f32> = group
            .iter()
            .flat_map(|f| data.chunk_of(f.ep, f.t))
            .collect();
        let width = group.first().map_or(0, |f| f.ep.actions.width());
        let dims = [group.len(), data.chunk, width];
        let actions = Tensor::from_data(TensorData::new(actions, dims), &self.device);
        Ok((obs, images, actions))
    }

    fn estimate(
        &self,
        group: &[TeacherFrame<'_>],
        spec: &InterventionSpec,
        draws: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<Relevance> {
        let (obs, images, actions) = self.batch(group)?;
        let flows = (0..draws)
            .map(|_| FlowSample::draw(actions.clone(), &self.cfg.policy, rng))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        estimate(self.net, &obs, &images, &flows, spec, rng)
    }
}

/// Spreads each candidate's mass of a within-view distribution `q` (over `ids`) evenly over its
/// patches; a patch several candidates cover takes a share of each (`cover`).
fn spread(spec: &InterventionSpec, ids: &[usize], q: &[f64], cover: &[usize]) -> Vec<f64> {
    let cands = spec.candidates.as_slice();
    let mut m = vec![0.0f64; PATCHES_PER_VIEW];
    for (&id, &qc) in ids.iter().zip(q) {
        let c = cands[id];
        let n = c.patches().count() as f64;
        for p in c.patches() {
            m[p] += qc / n / cover[p].max(1) as f64;
        }
    }
    let s: f64 = m.iter().sum();
    if s > 0.0 {
        m.iter_mut().for_each(|x| *x /= s);
    }
    m
}

fn distribution(spec: &InterventionSpec, r: &[f64]) -> Vec<f64> {
    let r: Vec<f32> = r.iter().map(|&x| x as f32).collect();
    relevance_to_distribution(&r, spec.norm)
        .into_iter()
        .map(f64::from)
        .collect()
}

/// The dense maps of one estimator: per frame the joint map, the within-view maps under uniform
/// camera weights and the camera weights over uniform views; and the split-half pairs.
struct Dense {
    joint: Vec<Vec<f64>>,
    within: Vec<Vec<f64>>,
    camera: Vec<Vec<f64>>,
    halves: (Vec<f64>, Vec<f64>),
}

fn dense(
    m: &Measure<'_>,
    frames: &[TeacherFrame<'_>],
    spec: &InterventionSpec,
    seed: u64,
) -> Result<Dense> {
    let views = m.net.views();
    let n_cand = spec.candidates.len();
    let all: Vec<usize> = (0..n_cand).collect();
    let mut cover = vec![0usize; PATCHES_PER_VIEW];
    for c in spec.candidates.as_slice() {
        for p in c.patches() {
            cover[p] += 1;
        }
    }
    let half_draws = (spec.draws / 2).max(1);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Dense {
        joint: Vec::new(),
        within: Vec::new(),
        camera: Vec::new(),
        halves: (Vec::new(), Vec::new()),
    };
    let uniform_cam = vec![1.0 / views as f64; views];
    let flat = vec![vec![1.0 / PATCHES_PER_VIEW as f64; PATCHES_PER_VIEW]; views];
    for group in frames.chunks(GROUP) {
        let a = m.estimate(group, spec, half_draws, &mut rng)?;
        let b = m.estimate(group, spec, half_draws, &mut rng)?;
        for i in 0..group.len() {
            // Block responses by candidate id, the two halves averaged.
            let by_id = |r: &Relevance, v: usize| -> Vec<f64> {
                let mut row = vec![0.0f64; n_cand];
                for (k, &id) in r.sampled[i][v].iter().enumerate() {
                    row[id] = f64::from(r.r_block[i][v][k]);
                }
                row
            };
            let mut within = Vec::with_capacity(views);
            for v in 0..views {
                let (ra, rb) = (by_id(&a, v), by_id(&b, v));
                out.halves.0.extend_from_slice(&ra);
                out.halves.1.extend_from_slice(&rb);
                let avg: Vec<f64> = ra.iter().zip(&rb).map(|(x, y)| 0.5 * (x + y)).collect();
                within.push(spread(spec, &all, &distribution(spec, &avg), &cover));
            }
            let cam: Vec<f64> = (0..views)
                .map(|v| 0.5 * f64::from(a.r_view[i][v] + b.r_view[i][v]))
                .collect();
            let w = distribution(spec, &cam);
            out.joint.push(join(&w, &within));
            out.within.push(join(&uniform_cam, &within));
            out.camera.push(join(&w, &flat));
        }
    }
    Ok(out)
}

/// Measures the teacher of `ctx`'s run on `net` (the frozen Stage I policy): see the module
/// docs. `max_frames` of the report's clean S_GT frames, spread evenly.
///
/// # Errors
/// Simulator, policy and relevance errors.
pub fn measure(ctx: &TrainContext, net: &PolicyNet, max_frames: usize) -> Result<TeacherCeiling> {
    let started = Instant::now();
    let cfg = &ctx.cfg;
    let condition = Condition::Clean;
    let seeds = actgaze_sim::sgt_seeds(cfg.eval.seed_start, cfg.eval.sgt_episodes);
    let episodes: Vec<EpisodeRecord> = seeds
        .iter()
        .map(|&s| actgaze_sim::dataset::record_episode_under(cfg.task, condition, s, &cfg.sim))
        .collect();
    let side = cfg.sim.image_side;
    let frames = frames(&episodes, side, cfg.eval.sgt_frames_per_episode, max_frames)?;
    let m = Measure {
        net,
        cfg,
        ctx,
        device: ctx.device.clone(),
    };
    let base = InterventionSpec::from_config(&cfg.gaze, side, ctx.data.mean_colour())?;
    let n_cand = base.candidates.len();
    let dense_spec = |estimator| InterventionSpec {
        k: n_cand,
        estimator,
        ..base.clone()
    };
    let masks: Vec<&[bool]> = frames.iter().map(|f| f.mask.as_slice()).collect();
    let mean_score = |maps: &[Vec<f64>]| -> f64 {
        maps.iter()
            .zip(&masks)
            .map(|(z, m)| score(z, m))
            .sum::<f64>()
            / frames.len().max(1) as f64
    };
    let mut by_estimator = std::collections::BTreeMap::new();
    let mut chosen = None;
    for estimator in [
        RelevanceEstimator::LossDifference,
        RelevanceEstimator::PredictionChange,
    ] {
        let d = dense(&m, &frames, &dense_spec(estimator), cfg.seed ^ 0x7EAC_4E12)?;
        by_estimator.insert(estimator.as_str().to_string(), mean_score(&d.joint));
        if estimator == base.estimator {
            chosen = Some(d);
        }
    }
    let d = chosen.expect("the configured estimator is one of the two");

    // Stage II's own targets: K sampled blocks per view, M draws.
    let views = net.views();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5A3B_1ED0);
    let (mut sampled_maps, mut holds, mut with_relevant) = (Vec::new(), 0usize, 0usize);
    let cover = vec![1usize; PATCHES_PER_VIEW];
    let mut at = 0;
    for group in frames.chunks(GROUP) {
        let r = m.estimate(group, &base, base.draws, &mut rng)?;
        for i in 0..group.len() {
            let mask = &frames[at + i].mask;
            let mut inner = Vec::with_capacity(views);
            for v in 0..views {
                let ids = &r.sampled[i][v];
                let q: Vec<f64> = r.q[i][v].iter().map(|&x| f64::from(x)).collect();
                inner.push(spread(&base, ids, &q, &cover));
                let view_mask = &mask[v * PATCHES_PER_VIEW..(v + 1) * PATCHES_PER_VIEW];
                if view_mask.iter().any(|&x| x) {
                    with_relevant += 1;
                    let cands = base.candidates.as_slice();
                    holds += usize::from(
                        ids.iter()
                            .any(|&id| cands[id].patches().any(|p| view_mask[p])),
                    );
                }
            }
            let w: Vec<f64> = r.w[i].iter().map(|&x| f64::from(x)).collect();
            sampled_maps.push(join(&w, &inner));
        }
        at += group.len();
    }
    let chance = masks
        .iter()
        .map(|m| m.iter().filter(|&&x| x).count() as f64 / m.len().max(1) as f64)
        .sum::<f64>()
        / frames.len().max(1) as f64;
    Ok(TeacherCeiling {
        condition,
        frames: frames.len(),
        chance,
        dense: mean_score(&d.joint),
        dense_within_view: mean_score(&d.within),
        dense_camera: mean_score(&d.camera),
        dense_by_estimator: by_estimator,
        sampled: mean_score(&sampled_maps),
        sampled_holds_relevant: holds as f64 / with_relevant.max(1) as f64,
        split_half: pearson(&d.halves.0, &d.halves.1),
        estimator: base.estimator,
        candidates: n_cand,
        k: base.k,
        draws: base.draws,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// Measures the run's teacher on its Stage I policy and writes `teacher.json` atomically,
/// unless it is there already and the run resumes; off with `eval.teacher_frames = 0` and on a
/// dataset without ground truth (not the simulator's).
///
/// # Errors
/// See [`measure`]; write errors naming the file.
pub fn ensure_ceiling(ctx: &TrainContext) -> Result<Option<TeacherCeiling>> {
    let n = ctx.cfg.eval.teacher_frames;
    if n == 0 || !ctx.source.simulated() {
        return Ok(None);
    }
    let path = ctx.run.root().join(TEACHER_FILE);
    if ctx.resume
        && let Some(t) = TeacherCeiling::read(ctx.run.root())?
    {
        return Ok(Some(t));
    }
    let net = ctx.load_policy(actgaze_core::stage::STAGE1, &ctx.device)?;
    let t = measure(ctx, &net, n)?;
    actgaze_core::run::write_json(&path, &t)?;
    Ok(Some(t))
}
