//! Perception pretraining of the ViT before Stage I (`[pretrain]`), the stand-in for the
//! pretrained vision-language backbone the paper's VLA starts from.
//!
//! Trained from scratch on the action loss alone, the encoder barely learns where things are
//! within the quick budget. The pretraining gives the encoder that skill first, from a dense,
//! noise-free signal: from the vision tokens alone it regresses where things are
//! ([`pose_targets`], z-scored) through [`PoseHead`], attention pooling over each view's tokens
//! and an MLP. What it locates is `[pretrain] targets` ([`PretrainTargets`]):
//! - `objects` (the presets): generic grounding, as a VLM backbone is pretrained on. It regresses
//!   the centres of the two objects the instruction names (in the world, relative to the gripper
//!   and to each other) and their yaws, and the keypoint term's one map puts every object of the
//!   scene at its centre (task objects, holders and distractors alike, [`object_keypoints`]).
//!   Nothing tells it which part of which object matters for the task.
//! - `task_parts` (a privileged ablation): the grasp point, the target's entry and the object's
//!   tip, the centres of the very parts S_GT's ground truth is made of ([`keypoint_targets`]).
//!
//! With `keypoint_weight > 0` the first pooling scores are trained to locate those points in
//! each view: a dense signal per token, which a small object (a LEGO brick covers about two
//! head-camera pixels at 64 px) needs. The head is dropped afterwards; the network, saved as the
//! [`PRETRAINED`] checkpoint with freshly initialized (Stage I's) weights everywhere but the
//! encoder, is where Stage I starts.

use std::path::Path;

use actgaze_core::Stage;
use actgaze_core::config::{Kernels, OptimConfig, PretrainTargets};
use actgaze_core::{NormKind, Normalizer};
use actgaze_policy::{PolicyNet, save_checkpoint};
use actgaze_sim::tasks::YawSymmetry;
use actgaze_sim::{Dataset, Episode};
use actgaze_vision::gelu;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::log_softmax;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::context::{TrainContext, VIEWS};
use crate::data::{FrameRef, dataset_dir, replay_demos};
use crate::error::Result;
use crate::parallel::{ScalarF32, mean_loss_grads};
use crate::policy_stage::{PolicyInit, policy_contents};
use crate::stage_loop::{Begin, Method, StageSummary, StepAt, StepOutput, Trainee, Validated};
use crate::state::TrainerState;

/// The checkpoint name of the pretrained network.
pub use actgaze_core::stage::PRETRAINED;
/// Regression targets per frame (see [`pose_targets`]).
pub const TARGETS: usize = 14;
/// Pooling queries per view in [`PoseHead`]; the first [`keypoint_maps`] are the keypoint
/// scores.
const QUERIES: usize = 4;
/// Keypoints located per view with `targets = "task_parts"`: the grasp point, the target's
/// entry, the object's tip.
pub const KEYPOINTS: usize = 3;

/// Keypoint maps per view: one per task part, or one map of every object.
pub fn keypoint_maps(targets: PretrainTargets) -> usize {
    match targets {
        PretrainTargets::TaskParts => KEYPOINTS,
        PretrainTargets::Objects | PretrainTargets::None => 1,
    }
}
/// Standard deviation of the keypoint targets' Gaussian over the token grid, in patches.
const KEYPOINT_SIGMA_PATCHES: f32 = 1.0;
/// Hidden width of [`PoseHead`]'s MLP.
const HIDDEN: usize = 128;
/// Validation frames.
const VAL_FRAMES: usize = 128;

/// Where things are at this step of `ep`, by `targets`.
///
/// `task_parts`: the grasp point and the entry in the world, the grasp point minus the gripper's
/// position, the entry minus the object's tip (metres). `objects`: the same four vectors of the
/// manipulated object's and the target object's centres ([`Episode::object_centres`]): the
/// object, the target object, the object minus the gripper, the target object minus the object.
/// Both end with the two yaw errors the grasp and the insertion check (radians): the gripper's to
/// the object's yaw (a half turn apart fit the fingers alike) and the object's to the target's
/// (under the task's symmetry). Round parts (straw, hose) have no yaw to see: both are 0 there.
pub fn pose_targets(ep: &Episode, targets: PretrainTargets) -> [f32; TARGETS] {
    let s = ep.state();
    let gripper = actgaze_sim::world::Vec3::new(s[0], s[1], s[2]);
    let (a, b, a_rel, b_rel) = match targets {
        PretrainTargets::TaskParts => {
            let (g, e, tip) = (ep.grasp_point(), ep.layout().entry, ep.tip());
            (g, e, g - gripper, e - tip)
        }
        PretrainTargets::Objects | PretrainTargets::None => {
            let c = ep.object_centres();
            (
                c.object,
                c.fixture,
                c.object - gripper,
                c.fixture - c.object,
            )
        }
    };
    let symmetry = ep.layout().symmetry;
    let grasp_yaw = match symmetry {
        YawSymmetry::Any => 0.0,
        _ => YawSymmetry::Half.error(ep.gripper().yaw, ep.object_yaw()),
    };
    let insert_yaw = symmetry.error(ep.object_yaw(), ep.layout().target_yaw);
    [
        a.x, a.y, a.z, b.x, b.y, b.z, a_rel.x, a_rel.y, a_rel.z, b_rel.x, b_rel.y, b_rel.z,
        grasp_yaw, insert_yaw,
    ]
}

/// Per view and keypoint map, the pixels `(x, y)` its points project to (empty: none in view).
pub type Keypoints = [Vec<Vec<(f32, f32)>>; VIEWS];

/// Projects `points` into each view of `ep`'s cameras, in pixels of a `side`-pixel image,
/// keeping those inside the image and in front of the camera.
fn project(ep: &Episode, side: usize, maps: &[Vec<actgaze_sim::world::Vec3>]) -> Keypoints {
    let cameras = ep.cameras();
    std::array::from_fn(|v| {
        maps.iter()
            .map(|points| {
                points
                    .iter()
                    .filter_map(|&p| {
                        let p = actgaze_sim::world::Pt3::from(p);
                        cameras[v].project(&p, side).filter(|&(x, y)| {
                            (0.0..side as f32).contains(&x) && (0.0..side as f32).contains(&y)
                        })
                    })
                    .collect()
            })
            .collect()
    })
}

/// `task_parts`' keypoints: where the grasp point, the entry and the tip project in each view
/// at this step of `ep` (one map each).
pub fn keypoint_targets(ep: &Episode, side: usize) -> Keypoints {
    let points = [ep.grasp_point(), ep.layout().entry, ep.tip()];
    let maps: Vec<Vec<_>> = points.iter().map(|&p| vec![p]).collect();
    project(ep, side, &maps)
}

/// `objects`' keypoints: one map per view holding the centre of every object of the scene
/// ([`Episode::object_centres`]: the two the instruction names, the holders, the distractors).
pub fn object_keypoints(ep: &Episode, side: usize) -> Keypoints {
    let c = ep.object_centres();
    let mut all = vec![c.object, c.fixture];
    all.extend(c.others);
    project(ep, side, &[all])
}

/// The keypoints of `targets` at this step of `ep`.
pub fn keypoints_of(ep: &Episode, side: usize, targets: PretrainTargets) -> Keypoints {
    match targets {
        PretrainTargets::TaskParts => keypoint_targets(ep, side),
        PretrainTargets::Objects | PretrainTargets::None => object_keypoints(ep, side),
    }
}

/// The keypoint term's targets for a batch of frames.
struct KeypointBatch {
    /// Per (frame, view) row, a distribution over the view's tokens for each map
    /// (`[rows, tokens, maps]`): the mean of one Gaussian of [`KEYPOINT_SIGMA_PATCHES`] per
    /// point, each normalized, so every object weighs the same.
    dist: Tensor<3>,
    /// Which maps have a point in view (`[rows, maps]`, 1 or 0).
    seen: Tensor<2>,
    /// How many do.
    count: usize,
    /// Maps per view.
    maps: usize,
}

fn keypoint_batch(
    points: &[Keypoints],
    side: usize,
    maps: usize,
    device: &Device,
) -> KeypointBatch {
    let grid = actgaze_core::grid::GRID;
    let patch = side as f32 / grid as f32;
    let tokens = grid * grid;
    let rows = points.len() * VIEWS;
    let mut dist = vec![0.0f32; rows * tokens * maps];
    let mut seen = vec![0.0f32; rows * maps];
    for (r, view) in points.iter().flatten().enumerate() {
        for (k, map) in view.iter().enumerate().take(maps) {
            if map.is_empty() {
                continue;
            }
            seen[r * maps + k] = 1.0;
            let mut acc = vec![0.0f32; tokens];
            for &(x, y) in map {
                let (px, py) = (x / patch, y / patch);
                let w: Vec<f32> = (0..tokens)
                    .map(|j| {
                        let (cx, cy) = ((j % grid) as f32 + 0.5, (j / grid) as f32 + 0.5);
                        let d2 = (cx - px).powi(2) + (cy - py).powi(2);
                        (-d2 / (2.0 * KEYPOINT_SIGMA_PATCHES.powi(2))).exp()
                    })
                    .collect();
                let total: f32 = w.iter().sum();
                for (a, x) in acc.iter_mut().zip(w) {
                    *a += x / total / map.len() as f32;
                }
            }
            for (j, x) in acc.into_iter().enumerate() {
                dist[(r * tokens + j) * maps + k] = x;
            }
        }
    }
    let count = seen.iter().filter(|&&x| x > 0.0).count();
    KeypointBatch {
        dist: Tensor::from_data(TensorData::new(dist, [rows, tokens, maps]), device),
        seen: Tensor::from_data(TensorData::new(seen, [rows, maps]), device),
        count,
        maps,
    }
}

/// [`pose_targets`] of every frame of every demonstration (see [`replay_demos`]).
///
/// # Errors
/// See [`replay_demos`].
pub fn demo_targets(
    data: &Dataset,
    dir: &Path,
    targets: PretrainTargets,
) -> Result<Vec<Vec<[f32; TARGETS]>>> {
    replay_demos(data, dir, |ep| pose_targets(ep, targets))
}

/// Attention pooling per view (`QUERIES` learned scores over the view's tokens, softmax over
/// tokens) and a two-layer MLP to the [`TARGETS`].
#[derive(Module, Debug)]
pub struct PoseHead {
    score: Linear,
    hidden: Linear,
    out: Linear,
}

impl PoseHead {
    /// A freshly initialized head for `views` views of `d`-wide tokens.
    pub fn new(d: usize, views: usize, device: &Device) -> Self {
        PoseHead {
            score: LinearConfig::new(d, QUERIES).init(device),
            hidden: LinearConfig::new(views * QUERIES * d, HIDDEN).init(device),
            out: LinearConfig::new(HIDDEN, TARGETS).init(device),
        }
    }

    /// The pose prediction and the pooling scores (their first [`KEYPOINTS`] columns are the
    /// keypoint logits).
    ///
    /// # Shapes
    /// - `tokens`: `[batch, views * n, d]`, view-major
    /// - output: `[batch, TARGETS]` and `[batch * views, n, QUERIES]`
    ///
    /// Its softmax and GELU run on `kernels` (the encoder's).
    pub fn forward(
        &self,
        tokens: Tensor<3>,
        views: usize,
        kernels: Kernels,
    ) -> (Tensor<2>, Tensor<3>) {
        let [b, n, d] = tokens.dims();
        let t = tokens.reshape([b * views, n / views, d]);
        let scores = self.score.forward(t.clone());
        let w = actgaze_vision::softmax(scores.clone(), 1, kernels);
        let pooled = w.swap_dims(1, 2).matmul(t);
        let x = pooled.reshape([b, views * QUERIES * d]);
        (
            self.out.forward(gelu(self.hidden.forward(x), kernels)),
            scores,
        )
    }
}

#[derive(Module, Debug)]
struct Pretrainer {
    net: PolicyNet,
    head: PoseHead,
}

/// The pose loss (mean squared error of normalized targets) of `frames`, and with `keypoints`
/// the keypoint term: the cross-entropy of each in-view keypoint's token distribution against
/// its target, summed over the in-view keypoints. The training term divides the sum by every
/// (frame, view, keypoint) slot, in view or not, so that micro-batches add up to the whole
/// batch.
fn pose_loss(
    model: &Pretrainer,
    ctx: &TrainContext,
    frames: &[FrameRef],
    targets: &Tensor<2>,
    keypoints: Option<&KeypointBatch>,
    device: &Device,
) -> Result<(Tensor<1>, Option<Tensor<1>>)> {
    let batch = ctx.data.batch(frames, device)?;
    let tokens = model.net.encode_vision(batch.obs.images)?;
    let (pred, scores) = model.head.forward(tokens, VIEWS, model.net.kernels());
    let pose = (pred - targets.clone()).square().mean();
    let keypoint = keypoints.map(|k| {
        let [rows, n, _] = scores.dims();
        let log_p = log_softmax(scores.slice([0..rows, 0..n, 0..k.maps]), 1);
        let ce = (k.dist.clone() * log_p)
            .sum_dim(1)
            .reshape([rows, k.maps])
            .neg();
        (ce * k.seen.clone()).sum()
    });
    Ok((pose, keypoint))
}

/// Where Stage I (and the joint ablation) start: [`PolicyInit::Scratch`] with `pretrain.optim.
/// steps = 0` or `targets = "none"`, else the [`PRETRAINED`] checkpoint, pretrained now unless the run directory
/// already holds it (it is deterministic in the run's config, which the directory is locked to).
///
/// # Errors
/// See [`pretrain_encoder`].
pub fn stage1_init(ctx: &mut TrainContext) -> Result<PolicyInit> {
    if ctx.cfg.pretrain.optim.steps == 0 || ctx.cfg.pretrain.targets == PretrainTargets::None {
        return Ok(PolicyInit::Scratch);
    }
    crate::recipe::ensure(ctx, Stage::Pretrain, true)?;
    Ok(PolicyInit::From(PRETRAINED.into()))
}

/// Pretrains the encoder for `pretrain.optim.steps` and saves the network as [`PRETRAINED`]
/// (both files atomically). The summary's `val_loss` is the validation pose loss, normalized
/// (1 = always predicting the mean; on round parts, whose two yaw targets are always 0, the
/// mean scores 12/14 = 0.86). Not resumable: an interrupted pretraining starts over.
///
/// # Errors
/// Dataset replay, batch, non-finite loss and checkpoint errors.
pub fn pretrain_encoder(ctx: &mut TrainContext) -> Result<StageSummary> {
    let mut method = PretrainMethod::new(ctx)?;
    crate::stage_loop::run(ctx, &mut method)
}

/// Perception pretraining as a [`Method`].
struct PretrainMethod {
    optim: OptimConfig,
    keypoint_weight: f32,
    /// Keypoint maps per view ([`keypoint_maps`]).
    maps: usize,
    side: usize,
    /// Per episode and step: the pose targets and the keypoints.
    replayed: Vec<Vec<([f32; TARGETS], Keypoints)>>,
    norm: Normalizer,
    val: Vec<FrameRef>,
}

impl PretrainMethod {
    fn new(ctx: &TrainContext) -> Result<Self> {
        let dir = dataset_dir(&ctx.cfg, ctx.data.dataset.task);
        let side = ctx.data.dataset.sim.image_side;
        let targets = ctx.cfg.pretrain.targets;
        let replayed = replay_demos(&ctx.data.dataset, &dir, |ep| {
            (pose_targets(ep, targets), keypoints_of(ep, side, targets))
        })?;
        let rows: Vec<[f32; TARGETS]> = replayed.iter().flatten().map(|r| r.0).collect();
        let norm = Normalizer::fit(NormKind::ZScore, &rows, TARGETS)?;
        Ok(PretrainMethod {
            optim: ctx.cfg.pretrain.optim.clone(),
            keypoint_weight: ctx.cfg.pretrain.keypoint_weight,
            maps: keypoint_maps(targets),
            side,
            replayed,
            norm,
            val: ctx.data.val_subset(VAL_FRAMES),
        })
    }

    fn points(&self, frames: &[FrameRef], device: &Device) -> KeypointBatch {
        let p: Vec<Keypoints> = frames
            .iter()
            .map(|f| self.replayed[f.episode][f.t].1.clone())
            .collect();
        keypoint_batch(&p, self.side, self.maps, device)
    }

    fn targets(&self, frames: &[FrameRef], device: &Device) -> Tensor<2> {
        let mut v: Vec<f32> = frames
            .iter()
            .flat_map(|f| self.replayed[f.episode][f.t].0)
            .collect();
        self.norm.normalize(&mut v);
        Tensor::<2>::from_data(TensorData::new(v, [frames.len(), TARGETS]), device)
    }
}

impl Method for PretrainMethod {
    type Models = Trainee<Pretrainer>;

    fn stage(&self) -> Stage {
        Stage::Pretrain
    }

    fn optim(&self) -> &OptimConfig {
        &self.optim
    }

    fn start(&mut self, ctx: &mut TrainContext) -> Result<Begin<Self::Models>> {
        let train_device = ctx.device.clone().autodiff();
        let (init_salt, _) = Stage::Pretrain.salts();
        let (net, head) = actgaze_vision::init_seeded(
            &train_device,
            ctx.cfg.seed.wrapping_add(init_salt),
            |host| {
                let net = ctx
                    .policy_config()
                    .init(host)?
                    .with_kernels(ctx.cfg.kernels);
                Ok::<_, crate::error::TrainError>((
                    net,
                    PoseHead::new(ctx.cfg.vision.d_model, VIEWS, host),
                ))
            },
        )?;
        Ok(Begin {
            models: Trainee::new(Pretrainer { net, head }, &self.optim),
            rng: ChaCha8Rng::seed_from_u64(ctx.cfg.seed ^ 0x9E7_0000),
            step: 0,
            slot: 'a',
            val_loss: None,
        })
    }

    fn step(
        &mut self,
        at: &StepAt<'_>,
        t: Self::Models,
        _rng: &mut ChaCha8Rng,
    ) -> Result<(Self::Models, StepOutput)> {
        let train_device = at.ctx.device.clone().autodiff();
        let frames = at.frames;
        let weight = self.keypoint_weight;
        let (grads, value) = mean_loss_grads(
            &t.model,
            frames.len(),
            self.optim.shards,
            |m, start, len| {
                let part = &frames[start..start + len];
                let keypoints = (weight > 0.0).then(|| self.points(part, &train_device));
                let targets = self.targets(part, &train_device);
                let (pose, keypoint) =
                    pose_loss(m, at.ctx, part, &targets, keypoints.as_ref(), &train_device)?;
                let slots = (len * VIEWS * self.maps) as f32;
                Ok(match keypoint {
                    Some(k) => pose + k * (weight / slots),
                    None => pose,
                })
            },
        )?;
        at.finite("pose loss", value)?;
        let (t, u) = t.update(grads, at.step, &self.optim);
        Ok((
            t,
            StepOutput {
                loss: value,
                line: u.line(),
                message: format!("loss {value:.4}"),
            },
        ))
    }

    /// The validation pose loss, and the mean cross-entropy per in-view keypoint map
    /// (`val_keypoint_loss`; ln 256 = 5.55 for a uniform guess).
    fn validate(&self, ctx: &TrainContext, t: &Self::Models) -> Result<Validated> {
        let m = t.model.valid();
        let (mut total, mut total_kp, mut seen) = (0.0f64, 0.0f64, 0.0f64);
        for c in self.val.chunks(32) {
            let keypoints = self.points(c, &ctx.device);
            let targets = self.targets(c, &ctx.device);
            let (l, kp) = pose_loss(&m, ctx, c, &targets, Some(&keypoints), &ctx.device)?;
            total += f64::from(l.into_scalar_f32()) * c.len() as f64;
            if let Some(kp) = kp {
                total_kp += f64::from(kp.into_scalar_f32());
            }
            seen += keypoints.count as f64;
        }
        Ok(Validated {
            loss: (total / self.val.len().max(1) as f64) as f32,
            keypoint_loss: Some(total_kp / seen.max(1.0)),
            sgt: None,
        })
    }

    fn resumable(&self) -> bool {
        false
    }

    fn save_resume(
        &self,
        _: &TrainContext,
        _: &Self::Models,
        _: &TrainerState,
        _: char,
    ) -> Result<()> {
        Ok(())
    }

    fn save_output(&self, ctx: &TrainContext, t: &Self::Models, _: &TrainerState) -> Result<()> {
        save_checkpoint(
            &t.model.net.valid(),
            &policy_contents(ctx, &ctx.policy_config()),
            &ctx.run.checkpoint(PRETRAINED),
            &ctx.run.checkpoint_meta(PRETRAINED),
        )?;
        Ok(())
    }
}
