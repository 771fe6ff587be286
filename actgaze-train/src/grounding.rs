//! The visual-grounding baselines of the paper's Table III on the one [`crate::stage_loop`]:
//! CoT grounding (`L_act + box_weight * L_box`, the expert conditioned on the label boxes) and
//! implicit grounding (`L_act + recon_weight * L_recon`, a training-only crop decoder), see
//! `actgaze_policy::grounding` for the networks.
//!
//! **Fair comparison.** Each baseline runs in two phases that mirror ActGaze's Stage II and
//! Stage III. The head phase ([`Stage::GroundingHead`]) trains the fresh grounding part (box
//! head and box embedding, or crop decoder) on Stage I's frozen policy with Stage II's optimizer
//! settings and steps, as ActGaze's gaze head gets them; then the policy phase
//! ([`Stage::Grounding`]) trains policy and grounding part together with Stage III's optimizer
//! settings for Stage III's steps on Stage III's batches and flow draws (the base's and Stage
//! III's rng salt). So the policy takes as many optimization steps as the base and ActGaze,
//! from the same Stage I policy, and the three differ only in their extra term; evaluation uses
//! the same seeds. Without the head phase, a fresh head trained only at Stage III's fine-tuning
//! rate for 100 steps learned nothing (the quick preset's reconstruction loss stayed at 0.023,
//! the value of a constant grey crop) and the baseline was the base.
//!
//! **Supervision.** The boxes are the simulator's object-level boxes of the two objects every
//! instruction names (the manipulated object and the target, `actgaze_sim::OBJECT_NAMES`), not
//! the phase-specific relevance regions that S_GT scores. With `labels = "detector"` each exact
//! box passes once through the detector-noise model (`grounding.detector`): the labels are a
//! fixed function of the frame, as an offline detector run over the dataset would give them,
//! drawn from the run's seed apart from the training streams. `labels = "oracle"` takes the
//! exact boxes.

use actgaze_core::config::{BoxLabels, GroundingKind, OptimConfig};
use actgaze_core::detector::{DetectorNoise, NormBox};
use actgaze_core::{PixelBox, Stage};
use actgaze_policy::{BoxTargets, CropTargets, FlowSample, GroundingNetConfig, PolicyNet};
use actgaze_policy::{Observation, crop_pixels};
use actgaze_sim::observation::VIEWS;
use actgaze_sim::{OBJECTS, ObjectBoxes};
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::context::TrainContext;
use crate::data::FrameRef;
use crate::error::{Result, TrainError};
use crate::metrics::MetricLine;
use crate::parallel::{mean_terms_grads, slice};
use crate::policy_stage::{PolicyInit, start_policy, validation_loss};
use crate::stage_loop::{Begin, Method, StepAt, StepOutput, Trainee, Validated};
use crate::state::{PolicySaver, TrainerState};

/// Salt of the detector's noise stream, apart from every training stream.
const DETECTOR_SALT: u64 = 0xDE7E_C702;

/// One frame's label: per view, per object, `[cx, cy, w, h]` normalized, `None` when not
/// visible (or missed by the detector).
pub type FrameLabels = [[Option<[f32; 4]>; OBJECTS]; VIEWS];

/// Every frame's labels, `labels[episode][t]`, and the pixel boxes they came from.
#[derive(Debug, Clone)]
pub struct BoxLabelSet {
    /// Normalized labels.
    pub labels: Vec<Vec<FrameLabels>>,
    /// The same boxes in pixels (for crops).
    pub pixels: Vec<Vec<ObjectBoxes>>,
}

/// The labels of every frame of `ctx`'s dataset under `labels`: the exact object boxes or
/// their detections. Frame `(e, t)`'s detections are drawn from a generator seeded by the run's
/// seed, `e` and `t`, so they do not depend on which frames a batch holds.
///
/// # Errors
/// [`TrainError::RunDir`] when the dataset has no object boxes (a LeRobot dataset that does not
/// carry them).
pub fn box_labels(ctx: &TrainContext, labels: BoxLabels) -> Result<BoxLabelSet> {
    let data = &ctx.data.dataset;
    let side = data.image_side();
    if let Some(e) = data.episodes.iter().position(|e| !e.has_object_boxes()) {
        let path = match &ctx.source {
            crate::DataSource::LeRobot { dir, .. } => dir.clone(),
            crate::DataSource::Simulator => crate::data::dataset_dir(&ctx.cfg, ctx.cfg.task),
        };
        return Err(TrainError::RunDir {
            path,
            reason: format!(
                "episode {e} of the dataset has no object boxes (a LeRobot dataset that does \
                 not carry them); the grounding baselines need them: train them on the \
                 simulator's demonstrations or on a LeRobot dataset that actgaze exported from \
                 them"
            ),
        });
    }
    let noise = match labels {
        BoxLabels::Detector => ctx.cfg.grounding.detector,
        BoxLabels::Oracle => DetectorNoise::exact(),
    };
    let mut out = BoxLabelSet {
        labels: Vec::with_capacity(data.episodes.len()),
        pixels: Vec::with_capacity(data.episodes.len()),
    };
    for (e, ep) in data.episodes.iter().enumerate() {
        let (mut norm, mut pixels) = (Vec::new(), Vec::new());
        for (t, frame) in ep.object_boxes.iter().enumerate() {
            let mut rng = ChaCha8Rng::seed_from_u64(
                ctx.cfg.seed ^ DETECTOR_SALT ^ ((e as u64) << 32) ^ t as u64,
            );
            let detected: ObjectBoxes = std::array::from_fn(|v| {
                std::array::from_fn(|o| noise.detect(frame[v][o], side, &mut rng))
            });
            norm.push(std::array::from_fn(|v| {
                std::array::from_fn(|o| {
                    detected[v][o].map(|b| {
                        let n = NormBox::from_pixels(&b, side);
                        [n.cx, n.cy, n.w, n.h]
                    })
                })
            }));
            pixels.push(detected);
        }
        out.labels.push(norm);
        out.pixels.push(pixels);
    }
    Ok(out)
}

/// The box targets of a batch's frames.
pub fn box_targets(set: &BoxLabelSet, frames: &[FrameRef], device: &Device) -> BoxTargets {
    let labels: Vec<FrameLabels> = frames.iter().map(|f| set.labels[f.episode][f.t]).collect();
    BoxTargets::from_host(&labels, device)
}

/// The crop targets of a batch's frames: each labelled box's `crop x crop` crop of its view.
pub fn crop_targets(
    ctx: &TrainContext,
    set: &BoxLabelSet,
    frames: &[FrameRef],
    crop: usize,
    device: &Device,
) -> CropTargets {
    let side = ctx.data.dataset.image_side();
    let per = 3 * crop * crop;
    let b = frames.len();
    let mut pixels = vec![0.0f32; b * VIEWS * OBJECTS * per];
    let mut visible = vec![0.0f32; b * VIEWS * OBJECTS];
    let mut count = 0.0;
    for (i, f) in frames.iter().enumerate() {
        let bytes = ctx.data.dataset.episodes[f.episode].frame_bytes(f.t, side);
        let view_len = 3 * side * side;
        for v in 0..VIEWS {
            for o in 0..OBJECTS {
                let Some(PixelBox { x0, y0, x1, y1 }) = set.pixels[f.episode][f.t][v][o] else {
                    continue;
                };
                let at = (i * VIEWS + v) * OBJECTS + o;
                let view = &bytes[v * view_len..(v + 1) * view_len];
                pixels[at * per..(at + 1) * per].copy_from_slice(&crop_pixels(
                    view,
                    side,
                    [x0, y0, x1, y1],
                    crop,
                ));
                visible[at] = 1.0;
                count += 1.0;
            }
        }
    }
    CropTargets {
        pixels: Tensor::from_data(TensorData::new(pixels, [b, VIEWS, OBJECTS, per]), device),
        visible: Tensor::from_data(TensorData::new(visible, [b, VIEWS, OBJECTS]), device),
        count,
    }
}

/// A grounding baseline's phase as a [`Method`].
pub struct GroundingMethod {
    stage: Stage,
    kind: GroundingKind,
    /// The head phase: the policy's own weights frozen.
    head_only: bool,
    optim: OptimConfig,
    net: GroundingNetConfig,
    weight: f32,
    set: BoxLabelSet,
    saver: PolicySaver,
}

impl GroundingMethod {
    /// The phase `stage` (a [`Stage::GroundingHead`] or [`Stage::Grounding`]) of `ctx`'s run.
    ///
    /// # Errors
    /// [`TrainError::RunDir`] for a dataset without object boxes.
    pub fn new(ctx: &TrainContext, stage: Stage) -> Result<Self> {
        let (kind, labels, head_only) = match stage {
            Stage::GroundingHead { kind, labels } => (kind, labels, true),
            Stage::Grounding { kind, labels } => (kind, labels, false),
            _ => {
                return Err(actgaze_core::CoreError::config(
                    "method",
                    format!("{stage} is not a grounding baseline"),
                )
                .into());
            }
        };
        let g = &ctx.cfg.grounding;
        let net = GroundingNetConfig::new(kind, OBJECTS, g.hidden).with_crop_side(g.crop_side);
        let config = ctx.policy_config().with_grounding(Some(net.clone()));
        let mut optim = if head_only {
            ctx.cfg.stage2.optim.clone()
        } else {
            ctx.cfg.stage3.optim.clone()
        };
        if head_only {
            // Stage II's micro-batching is set for its relevance batch; the head phase's step is
            // an ordinary policy forward.
            optim.shards = ctx.cfg.stage3.optim.shards.min(optim.batch_size);
        }
        Ok(GroundingMethod {
            stage,
            kind,
            head_only,
            optim,
            net,
            weight: match kind {
                GroundingKind::Cot => g.box_weight,
                GroundingKind::Implicit => g.recon_weight,
            },
            set: box_labels(ctx, labels)?,
            saver: PolicySaver::new(ctx, &config),
        })
    }

    /// The two terms of frames `start..start + len` of a batch: `L_act` and the grounding loss.
    fn terms(
        &self,
        net: &PolicyNet,
        obs: &Observation,
        flow: &FlowSample,
        targets: &Targets,
        (start, len, n, whole): (usize, usize, usize, bool),
    ) -> Result<Vec<(f32, Tensor<1>)>> {
        let (o, f) = if whole {
            (obs.clone(), flow.clone())
        } else {
            slice(obs, flow, start, len)
        };
        let (act, aux) = match targets {
            Targets::Boxes(t) => {
                let t = if whole {
                    t.clone()
                } else {
                    t.slice(start, len, n)
                };
                actgaze_policy::cot_loss(net, &o, &f, &t)?
            }
            Targets::Crops(t) => {
                let t = if whole {
                    t.clone()
                } else {
                    t.slice(start, len, n)
                };
                actgaze_policy::implicit_loss(net, &o, &f, &t)?
            }
        };
        Ok(vec![(1.0, act.mean()), (self.weight, aux)])
    }
}

/// A batch's grounding targets.
enum Targets {
    Boxes(BoxTargets),
    Crops(CropTargets),
}

impl Method for GroundingMethod {
    type Models = Trainee<PolicyNet>;

    fn stage(&self) -> Stage {
        self.stage
    }

    fn optim(&self) -> &OptimConfig {
        &self.optim
    }

    fn start(&mut self, ctx: &mut TrainContext) -> Result<Begin<Self::Models>> {
        let mut begin = start_policy(
            ctx,
            &self.saver,
            self.stage,
            &self.optim,
            &PolicyInit::From(self.stage.source()),
        )?;
        if begin.models.model.grounding.is_none() {
            // The head phase's fresh start from Stage I's policy: the grounding part from its
            // own salt.
            let device = ctx.device.clone().autodiff();
            let model = begin.models.model;
            begin.models.model = actgaze_vision::init_seeded(
                &device,
                ctx.cfg.seed.wrapping_add(self.stage.salts().0),
                |host| Ok::<_, crate::error::TrainError>(model.with_grounding(&self.net, host)),
            )?;
        }
        if self.head_only {
            // Stage I's policy stays where it is; only the grounding part learns.
            let mut net = begin.models.model;
            net.prefix = net.prefix.no_grad();
            net.expert = net.expert.no_grad();
            begin.models.model = net;
        }
        Ok(begin)
    }

    fn step(
        &mut self,
        at: &StepAt<'_>,
        t: Self::Models,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Self::Models, StepOutput)> {
        let device = at.ctx.device.clone().autodiff();
        let batch = at.ctx.data.batch(at.frames, &device)?;
        let flow = FlowSample::draw(batch.actions.clone(), &at.ctx.cfg.policy, rng)?;
        let targets = match self.kind {
            GroundingKind::Cot => Targets::Boxes(box_targets(&self.set, at.frames, &device)),
            GroundingKind::Implicit => Targets::Crops(crop_targets(
                at.ctx,
                &self.set,
                at.frames,
                self.net.crop_side,
                &device,
            )),
        };
        let n = at.frames.len();
        let shards = self.optim.shards;
        let whole = crate::parallel::bounds(n, shards).len() == 1;
        let (grads, values) = mean_terms_grads(&t.model, n, shards, |net, start, len| {
            self.terms(net, &batch.obs, &flow, &targets, (start, len, n, whole))
        })?;
        let (act, aux) = (values[0], values[1]);
        at.finite("action loss", act)?;
        at.finite("grounding loss", aux)?;
        let (t, u) = t.update(grads, at.step, &self.optim);
        let name = match self.kind {
            GroundingKind::Cot => "box",
            GroundingKind::Implicit => "recon",
        };
        Ok((
            t,
            StepOutput {
                loss: act + self.weight * aux,
                line: MetricLine {
                    act_loss: Some(f64::from(act)),
                    grounding_loss: Some(f64::from(aux)),
                    ..u.line()
                },
                message: format!("act {act:.4}, {name} {aux:.4}"),
            },
        ))
    }

    fn validate(&self, ctx: &TrainContext, t: &Self::Models) -> Result<Validated> {
        // The acting path: CoT grounding conditioned on its own boxes.
        Ok(validation_loss(ctx, &t.model.valid())?.into())
    }

    fn save_resume(
        &self,
        ctx: &TrainContext,
        t: &Self::Models,
        state: &TrainerState,
        slot: char,
    ) -> Result<()> {
        t.save_resume(ctx, &self.saver, state, slot)
    }

    fn save_output(
        &self,
        ctx: &TrainContext,
        t: &Self::Models,
        state: &TrainerState,
    ) -> Result<()> {
        t.save_output(ctx, &self.stage.output(), &self.saver, state)
    }
}
