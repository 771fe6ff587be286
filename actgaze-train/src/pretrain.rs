//! Perception pretraining of the ViT before Stage I (`[pretrain]`), the stand-in for the
//! pretrained vision-language backbone the paper's VLA starts from.
//!
//! Trained from scratch on the action loss alone, the encoder barely learns where things are
//! within the quick budget: a policy that sees only the robot state reaches the same validation
//! loss and the same 0/50. The pretraining gives the encoder that skill first, from a signal that
//! is dense and noise-free: from the vision tokens alone it regresses the object's grasp point
//! and the target's entry in the world, the grasp point relative to the gripper and the entry
//! relative to the object's tip ([`pose_targets`], z-scored), through [`PoseHead`], attention
//! pooling over each view's tokens and an MLP. The head is dropped afterwards; the network,
//! saved as the [`PRETRAINED`] checkpoint with freshly initialized (Stage I's) weights
//! everywhere but the encoder, is where Stage I starts.

use std::path::Path;
use std::time::Instant;

use actgaze_core::config::OptimConfig;
use actgaze_core::{NormKind, Normalizer};
use actgaze_policy::{PolicyNet, save_checkpoint};
use actgaze_sim::tasks::YawSymmetry;
use actgaze_sim::{Dataset, Episode};
use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::gelu;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::context::{TrainContext, VIEWS};
use crate::data::{FrameRef, dataset_dir, replay_demos};
use crate::error::Result;
use crate::grads::clip_global_norm;
use crate::parallel::{ScalarF32, mean_loss_grads};
use crate::policy_stage::{PolicyInit, StageSummary, make_optimizer, policy_contents};
use crate::schedule::learning_rate;

/// The checkpoint name of the pretrained network.
pub const PRETRAINED: &str = "pretrained";
/// The seed salt of Stage I's initialization: the pretrained network's other weights are
/// exactly the ones Stage I from scratch would start with.
const STAGE1_SALT: u64 = 1;
/// Regression targets per frame (see [`pose_targets`]).
pub const TARGETS: usize = 14;
/// Pooling queries per view in [`PoseHead`].
const QUERIES: usize = 4;
/// Hidden width of [`PoseHead`]'s MLP.
const HIDDEN: usize = 128;
/// Validation frames.
const VAL_FRAMES: usize = 128;

/// Where things are at this step of `ep`: the grasp point and the entry in the world, the grasp
/// point minus the gripper's position, the entry minus the object's tip (metres), and the two
/// yaw errors the grasp and the insertion check (radians): the gripper's to the object's grasp
/// yaw (a half turn apart fit the fingers alike) and the object's to the target's (under the
/// task's symmetry). Round parts (straw, hose) have no yaw to see: both are 0 there.
pub fn pose_targets(ep: &Episode) -> [f32; TARGETS] {
    let (g, e, tip) = (ep.grasp_point(), ep.layout().entry, ep.tip());
    let s = ep.state();
    let symmetry = ep.layout().symmetry;
    let grasp_yaw = match symmetry {
        YawSymmetry::Any => 0.0,
        _ => YawSymmetry::Half.error(ep.gripper().yaw, ep.object_yaw()),
    };
    let insert_yaw = symmetry.error(ep.object_yaw(), ep.layout().target_yaw);
    [
        g.x,
        g.y,
        g.z,
        e.x,
        e.y,
        e.z,
        g.x - s[0],
        g.y - s[1],
        g.z - s[2],
        e.x - tip.x,
        e.y - tip.y,
        e.z - tip.z,
        grasp_yaw,
        insert_yaw,
    ]
}

/// [`pose_targets`] of every frame of every demonstration (see [`replay_demos`]).
///
/// # Errors
/// See [`replay_demos`].
pub fn demo_targets(data: &Dataset, dir: &Path) -> Result<Vec<Vec<[f32; TARGETS]>>> {
    replay_demos(data, dir, pose_targets)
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

    /// # Shapes
    /// - `tokens`: `[batch, views * n, d]`, view-major
    /// - output: `[batch, TARGETS]`
    pub fn forward(&self, tokens: Tensor<3>, views: usize) -> Tensor<2> {
        let [b, n, d] = tokens.dims();
        let t = tokens.reshape([b * views, n / views, d]);
        let w = actgaze_vision::softmax(self.score.forward(t.clone()), 1);
        let pooled = w.swap_dims(1, 2).matmul(t);
        let x = pooled.reshape([b, views * QUERIES * d]);
        self.out.forward(gelu(self.hidden.forward(x)))
    }
}

#[derive(Module, Debug)]
struct Pretrainer {
    net: PolicyNet,
    head: PoseHead,
}

/// The pose loss (mean squared error of normalized targets) of `frames`.
fn pose_loss(
    model: &Pretrainer,
    ctx: &TrainContext,
    frames: &[FrameRef],
    targets: &Tensor<2>,
    device: &Device,
) -> Result<Tensor<1>> {
    let batch = ctx.data.batch(frames, device)?;
    let tokens = model.net.encode_vision(batch.obs.images)?;
    let pred = model.head.forward(tokens, VIEWS);
    Ok((pred - targets.clone()).square().mean())
}

/// Where Stage I (and the joint ablation) start: [`PolicyInit::Scratch`] with `pretrain.optim.
/// steps = 0`, else the [`PRETRAINED`] checkpoint, pretrained now unless the run directory
/// already holds it (it is deterministic in the run's config, which the directory is locked to).
///
/// # Errors
/// See [`pretrain_encoder`].
pub fn stage1_init(ctx: &mut TrainContext) -> Result<PolicyInit> {
    if ctx.cfg.pretrain.optim.steps == 0 {
        return Ok(PolicyInit::Scratch);
    }
    if ctx.run.checkpoint_meta(PRETRAINED).is_file() {
        println!(
            "{PRETRAINED}: saved in {}, reused",
            ctx.run.root().display()
        );
    } else {
        let s = pretrain_encoder(ctx)?;
        println!(
            "{PRETRAINED}: {} steps, validation pose loss {:.4} (1 = the mean) ({:.0} s)",
            s.steps, s.val_loss, s.wall_s
        );
    }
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
    let started = Instant::now();
    let optim_cfg: OptimConfig = ctx.cfg.pretrain.optim.clone();
    let dir = dataset_dir(&ctx.cfg, ctx.data.dataset.task);
    let per_frame = demo_targets(&ctx.data.dataset, &dir)?;
    let rows: Vec<[f32; TARGETS]> = per_frame.iter().flatten().copied().collect();
    let norm = Normalizer::fit(NormKind::ZScore, &rows, TARGETS)?;
    let targets = |frames: &[FrameRef], device: &Device| {
        let mut v: Vec<f32> = frames
            .iter()
            .flat_map(|f| per_frame[f.episode][f.t])
            .collect();
        norm.normalize(&mut v);
        Tensor::<2>::from_data(TensorData::new(v, [frames.len(), TARGETS]), device)
    };

    let net_config = ctx.policy_config();
    let train_device = ctx.device.clone().autodiff();
    train_device.seed(ctx.cfg.seed.wrapping_add(STAGE1_SALT));
    let net = net_config.init(&train_device)?;
    let head = PoseHead::new(ctx.cfg.vision.d_model, VIEWS, &train_device);
    let mut model = Pretrainer { net, head };
    let mut optim = make_optimizer(&optim_cfg);
    let mut rng = ChaCha8Rng::seed_from_u64(ctx.cfg.seed ^ 0x9E7_0000);
    let val = ctx.data.val_subset(VAL_FRAMES);
    let progress = ctx.progress("pretrain", optim_cfg.steps as u64, 0);
    let mut val_loss = f32::NAN;
    for step in 0..optim_cfg.steps {
        let frames = ctx.data.sample_train(optim_cfg.batch_size, &mut rng);
        let (grads, value) =
            mean_loss_grads(&model, frames.len(), optim_cfg.shards, |m, start, len| {
                let part = &frames[start..start + len];
                pose_loss(m, ctx, part, &targets(part, &train_device), &train_device)
            })?;
        crate::policy_stage::check_finite("pose loss", value, "pretrain", step, ctx, &frames)?;
        let (grads, grad_norm) = clip_global_norm(&model, grads, optim_cfg.grad_clip);
        let lr = learning_rate(step, &optim_cfg);
        model = optim.step(lr, model, grads);
        progress.set_position(step as u64 + 1);
        let mut record = vec![("loss", value as f64), ("lr", lr), ("grad_norm", grad_norm)];
        if (step + 1) % optim_cfg.val_every == 0 || step + 1 == optim_cfg.steps {
            let m = model.valid();
            let mut total = 0.0f64;
            for c in val.chunks(32) {
                let l = pose_loss(&m, ctx, c, &targets(c, &ctx.device), &ctx.device)?;
                total += f64::from(l.into_scalar_f32()) * c.len() as f64;
            }
            val_loss = (total / val.len().max(1) as f64) as f32;
            record.push(("val_loss", val_loss as f64));
            ctx.line(
                &progress,
                format!(
                    "pretrain step {}: pose loss {value:.4}, val {val_loss:.4}",
                    step + 1
                ),
            );
        }
        ctx.metrics.log("pretrain", step + 1, &record)?;
    }
    progress.finish_and_clear();
    save_checkpoint(
        &model.net.valid(),
        &policy_contents(ctx, &net_config),
        &ctx.run.checkpoint(PRETRAINED),
        &ctx.run.checkpoint_meta(PRETRAINED),
    )?;
    Ok(StageSummary {
        stage: "pretrain".into(),
        steps: optim_cfg.steps,
        val_loss,
        stopped_early: false,
        wall_s: started.elapsed().as_secs_f64(),
    })
}
