//! Stage II, action-to-gaze distillation: the Stage I policy is frozen (evaluated on the
//! inference device, no autodiff, so its weights cannot change) and a gaze head `G_phi` is
//! trained from scratch on the counterfactual relevance of each batch ([`crate::relevance`]):
//! `L_gaze = - sum_v w_{t,v} sum_k q_{t,v,k} log q_hat_{t,v,k}` plus the camera-mass term.

use actgaze_core::Stage;
use actgaze_core::config::OptimConfig;
use actgaze_gaze::{
    GazeHead, GazeHeadConfig, GazeInput, GazeLossConfig, GazeLossInput, GazeTargets,
    SampledCandidates,
};
use actgaze_policy::{FlowSample, PolicyNet};
use burn::module::Module;
use burn::optim::GradientsParams;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::context::TrainContext;
use crate::data::FrameRef;
use crate::error::Result;
use crate::metrics::MetricLine;
use crate::parallel::ScalarF32;
use crate::relevance::{EstimateOptions, InterventionSpec, Relevance, estimate_with};
use crate::stage_loop::{Begin, Method, StepAt, StepOutput, Trainee, Validated, make_optimizer};
use crate::state::{GazeSaver, TrainerState, start_or_resume};
use crate::token_cache::{SharedTokenCache, TokenCache, lock};

/// Frames of the fixed validation batch of Stage II.
pub const VAL_FRAMES: usize = 32;

/// The gaze head configuration of a run (token width and context from the policy).
pub fn head_config(ctx: &TrainContext) -> GazeHeadConfig {
    let d = ctx.cfg.vision.d_model;
    GazeHeadConfig::from_core(&ctx.cfg.gaze, d, 2 * d, crate::VIEWS)
}

/// The intervention settings of a run.
///
/// # Errors
/// Core errors for an invalid candidate set.
pub fn intervention_spec(ctx: &TrainContext) -> Result<InterventionSpec> {
    InterventionSpec::from_config(
        &ctx.cfg.gaze,
        ctx.cfg.sim.image_side,
        ctx.data.mean_colour(),
    )
}

/// One batch's relevance, with the frozen policy's context vector for the head.
pub struct RelevanceBatch {
    /// The relevance estimate.
    pub relevance: Relevance,
    /// Context `[B, 2D]` (pooled language and state tokens).
    pub context: burn::tensor::Tensor<2>,
}

/// Estimates the relevance of `frames` with the frozen `policy`, its clean vision tokens read
/// from (and added to) `cache` when one is given: a cache of `policy`'s own ViT.
///
/// # Errors
/// Data, policy and intervention errors.
pub fn relevance_batch(
    ctx: &TrainContext,
    policy: &PolicyNet,
    spec: &InterventionSpec,
    frames: &[FrameRef],
    cache: Option<&SharedTokenCache>,
    rng: &mut ChaCha8Rng,
) -> Result<RelevanceBatch> {
    let batch = ctx.data.batch(frames, &ctx.device)?;
    let images = ctx.data.images(frames)?;
    let flows = (0..spec.draws)
        .map(|_| FlowSample::draw(batch.actions.clone(), &ctx.cfg.policy, rng))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let mut options = EstimateOptions::for_net(policy);
    if let Some(cache) = cache {
        options.clean_tokens = Some(lock(cache).tokens(
            &ctx.data,
            || policy.clone(),
            &ctx.device,
            frames,
            &ctx.device,
        )?);
    }
    let relevance = estimate_with(policy, &batch.obs, &images, &flows, spec, rng, options)?;
    let prefix =
        policy.prefix_from_tokens(&batch.obs.with_tokens(relevance.clean_tokens.clone()))?;
    Ok(RelevanceBatch {
        relevance,
        context: prefix.context(),
    })
}

/// The gaze loss of `head` on one relevance batch (on the head's device).
///
/// # Errors
/// Gaze errors.
pub fn gaze_loss(
    head: &GazeHead,
    spec: &InterventionSpec,
    batch: &RelevanceBatch,
    camera_mass_weight: f32,
) -> Result<actgaze_gaze::GazeLossOutput> {
    let targets = gaze_targets(&batch.relevance, spec)?;
    gaze_loss_on(head, spec, batch, &targets, camera_mass_weight)
}

/// [`gaze_loss`] with the batch's targets already built ([`gaze_targets`]).
///
/// # Errors
/// Gaze errors.
pub fn gaze_loss_on(
    head: &GazeHead,
    spec: &InterventionSpec,
    batch: &RelevanceBatch,
    targets: &GazeTargets,
    camera_mass_weight: f32,
) -> Result<actgaze_gaze::GazeLossOutput> {
    let device = head.devices().first().cloned().unwrap_or_default();
    let r = &batch.relevance;
    let tokens = r.clean_tokens.clone().to_device(&device);
    let context = batch.context.clone().to_device(&device);
    let out = head.forward(GazeInput::new(tokens, context))?;
    let candidates = SampledCandidates::new(&spec.candidates, &r.sampled)?;
    let loss = GazeLossConfig::new()
        .with_camera_mass_weight(camera_mass_weight)
        .init()?;
    Ok(loss.forward(GazeLossInput::new(out.logits, &candidates, targets)?)?)
}

/// The ground-truth masks (`[views * 256]` each) of demonstration `frames`; empty when the
/// dataset has no ground truth (a LeRobot dataset).
fn ground_truth_masks(ctx: &TrainContext, frames: &[FrameRef]) -> Result<Vec<Vec<bool>>> {
    let grid = actgaze_core::PatchGrid::new(ctx.data.dataset.image_side())?;
    Ok(frames
        .iter()
        .filter_map(|f| {
            let boxes = ctx.data.dataset.episodes[f.episode].gt_boxes.get(f.t)?;
            Some(
                boxes
                    .iter()
                    .flat_map(|b| {
                        actgaze_core::sgt::boxes_to_patch_mask(
                            b,
                            grid,
                            actgaze_core::sgt::MIN_PATCH_COVERAGE,
                        )
                    })
                    .collect(),
            )
        })
        .collect())
}

/// S_GT of `head` on the validation batch, over the frames with something relevant in view;
/// `None` without ground truth.
fn head_sgt(head: &GazeHead, b: &RelevanceBatch, masks: &[Vec<bool>]) -> Result<Option<f64>> {
    if masks.len() != b.relevance.q.len() {
        return Ok(None);
    }
    let out = head.forward(GazeInput::new(
        b.relevance.clean_tokens.clone(),
        b.context.clone(),
    ))?;
    let [_, p] = out.g_hat.dims();
    let g: Vec<f32> = out.g_hat.try_into_vec_as::<f32>().expect("f32 map");
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (map, mask) in g.chunks(p).zip(masks) {
        if mask.iter().any(|&m| m) {
            sum += f64::from(actgaze_core::sgt::frame_alignment(map, mask)?);
            n += 1;
        }
    }
    Ok((n > 0).then(|| sum / n as f64))
}

/// The targets `q` and `w` of a relevance estimate.
///
/// # Errors
/// [`actgaze_gaze::GazeError`] when they are not distributions.
pub fn gaze_targets(r: &Relevance, spec: &InterventionSpec) -> Result<GazeTargets> {
    let (b, v) = (r.q.len(), r.q.first().map_or(0, Vec::len));
    Ok(GazeTargets::new(
        b,
        v,
        spec.k,
        r.q.iter().flatten().flatten().copied().collect(),
        r.w.iter().flatten().copied().collect(),
    )?)
}

/// The fixed validation batch of a Stage II run.
enum Validation {
    /// Relevance targets (counterfactual supervision): the gaze loss.
    Relevance(Box<RelevanceBatch>),
    /// The action-only ablation: the frozen policy's action loss on modulated tokens (batch on
    /// the inference device).
    Action(Box<(crate::data::TrainBatch, FlowSample)>),
}

/// How a Stage II head is supervised.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Supervision {
    /// The paper's Stage II: counterfactual relevance targets (`L_gaze`).
    Counterfactual,
    /// The "without counterfactual supervision" ablation: no relevance targets; the head's map
    /// rescales the frozen policy's vision tokens ([`actgaze_gaze::modulate_tokens`]:
    /// `tokens * N * g_hat`, the identity for a uniform map) and the frozen policy's action loss
    /// on the rescaled tokens is backpropagated into the head alone.
    ActionOnly,
}

impl Supervision {
    /// The supervision of a Stage II stage: [`Stage::GazeActionOnly`] is the ablation, every
    /// other stage the paper's.
    pub fn of(stage: Stage) -> Supervision {
        match stage {
            Stage::GazeActionOnly => Supervision::ActionOnly,
            _ => Supervision::Counterfactual,
        }
    }
}

/// One step's loss of the action-only ablation: the frozen policy's mean action loss on vision
/// tokens rescaled by the head's map, and the map's normalized entropy (1 = uniform).
///
/// The clean tokens and the context come from `frozen` on the inference device (no graph is
/// built for them: an autodiff forward that is never backpropagated keeps its graph alive);
/// `loss_policy` (the same weights on the head's device) reads the modulated tokens, so the
/// action loss reaches the head's parameters.
fn action_only_loss(
    head: &GazeHead,
    frozen: &PolicyNet,
    loss_policy: &PolicyNet,
    obs: &actgaze_policy::Observation,
    flow: &FlowSample,
) -> Result<(burn::tensor::Tensor<1>, f32)> {
    let device = obs.images.device();
    let inner = actgaze_policy::TokenObservation {
        vision_tokens: frozen.encode_vision(obs.images.clone().without_autodiff())?,
        state: obs.state.clone().without_autodiff(),
        language: actgaze_policy::LanguageTokens {
            ids: obs.language.ids.clone().without_autodiff(),
            padding: obs.language.padding.clone().without_autodiff(),
        },
    };
    let context = frozen.prefix_from_tokens(&inner)?.context();
    let tokens = inner.vision_tokens.to_device(&device).detach();
    let context = context.to_device(&device).detach();
    let g_hat = head.forward(GazeInput::new(tokens.clone(), context))?.g_hat;
    let entropy = normalized_entropy(g_hat.clone());
    let modulated = actgaze_gaze::modulate_tokens(tokens, g_hat, None)?;
    let loss = loss_policy.loss(&obs.with_tokens(modulated), flow)?.mean();
    Ok((loss, entropy))
}

/// Mean over the batch of `H(g) / ln N` (1 for a uniform map, 0 for a point mass).
fn normalized_entropy(g: burn::tensor::Tensor<2>) -> f32 {
    let [_, n] = g.dims();
    let rows: Vec<f32> = g.try_into_vec_as::<f32>().expect("f32 map");
    let b = rows.len() / n.max(1);
    let total: f64 = rows
        .chunks(n)
        .map(|r| {
            -r.iter()
                .filter(|&&p| p > 0.0)
                .map(|&p| p as f64 * (p as f64).ln())
                .sum::<f64>()
        })
        .sum();
    (total / b.max(1) as f64 / (n as f64).ln()) as f32
}

/// A gaze head and its optimizer at the start of the stage `name`: from its newest resume slot
/// when the run resumes, else fresh from Stage II's salts.
///
/// # Errors
/// Resume-slot and model errors.
pub(crate) fn start_head(
    ctx: &mut TrainContext,
    name: &str,
    optim: &OptimConfig,
) -> Result<Begin<Trainee<GazeHead>>> {
    let train_device = ctx.device.clone().autodiff();
    let (init_salt, rng_salt) = Stage::Gaze { round: 1 }.salts();
    let seed = ctx.cfg.seed;
    let start = start_or_resume(
        ctx,
        &GazeSaver,
        name,
        || make_optimizer(optim),
        &train_device,
        |ctx| {
            let head =
                actgaze_vision::init_seeded(&train_device, seed.wrapping_add(init_salt), |host| {
                    Ok::<_, crate::error::TrainError>(head_config(ctx).init(host)?)
                })?;
            Ok((head, ChaCha8Rng::seed_from_u64(seed.wrapping_add(rng_salt))))
        },
    )?;
    Ok(start.into())
}

/// Stage II as a [`Method`]: the gaze head of [`Stage::Gaze`] (counterfactual relevance
/// targets) or of [`Stage::GazeActionOnly`] (the ablation), learning from the frozen policy
/// [`Stage::source`].
pub struct GazeMethod {
    stage: Stage,
    optim: OptimConfig,
    /// The frozen policy on the inference device.
    policy: PolicyNet,
    /// The same weights on the training device, for the ablation's backward pass.
    policy_ad: Option<PolicyNet>,
    spec: InterventionSpec,
    camera_mass_weight: f32,
    /// The fixed validation batch (built after the head's initialization, in [`Method::start`]).
    val: Option<Validation>,
    /// The validation frames' ground-truth masks (`[frames][views * 256]`), for `val_sgt`.
    val_masks: Vec<Vec<bool>>,
    /// The run's cache of the frozen policy's vision tokens, taken in [`Method::start`].
    cache: Option<SharedTokenCache>,
}

impl GazeMethod {
    /// Stage II `stage` of `ctx`'s run: loads its frozen policy.
    ///
    /// # Errors
    /// Checkpoint errors naming the file; an invalid candidate set.
    pub fn new(ctx: &TrainContext, stage: Stage) -> Result<Self> {
        let source = stage.source();
        let policy = ctx.load_policy(&source, &ctx.device)?;
        // The ablation backpropagates through the frozen policy, so it needs it on autodiff.
        let policy_ad = match Supervision::of(stage) {
            Supervision::ActionOnly => {
                Some(ctx.load_policy(&source, &ctx.device.clone().autodiff())?)
            }
            Supervision::Counterfactual => None,
        };
        Ok(GazeMethod {
            stage,
            optim: ctx.cfg.stage2.optim.clone(),
            policy,
            policy_ad,
            spec: intervention_spec(ctx)?,
            camera_mass_weight: ctx.cfg.gaze.camera_mass_weight,
            val: None,
            val_masks: Vec::new(),
            cache: None,
        })
    }
}

impl Method for GazeMethod {
    type Models = Trainee<GazeHead>;

    fn stage(&self) -> Stage {
        self.stage
    }

    fn optim(&self) -> &OptimConfig {
        &self.optim
    }

    fn start(&mut self, ctx: &mut TrainContext) -> Result<Begin<Self::Models>> {
        let start = start_head(ctx, &self.stage.name(), &self.optim)?;
        if self.policy_ad.is_none() {
            let verbose = ctx.verbose;
            self.cache = TokenCache::shared(ctx, &self.policy, verbose);
        }
        // A fixed validation batch: the same frames, candidates and (t, noise) at every pass.
        let val_frames = ctx.data.val_subset(VAL_FRAMES);
        self.val_masks = ground_truth_masks(ctx, &val_frames)?;
        let mut val_rng = ChaCha8Rng::seed_from_u64(ctx.cfg.seed ^ 0x5EED_0000_0000_0002);
        self.val = Some(match &self.policy_ad {
            None => Validation::Relevance(Box::new(relevance_batch(
                ctx,
                &self.policy,
                &self.spec,
                &val_frames,
                self.cache.as_ref(),
                &mut val_rng,
            )?)),
            Some(_) => {
                let batch = ctx.data.batch(&val_frames, &ctx.device)?;
                let flow = FlowSample::draw(batch.actions.clone(), &ctx.cfg.policy, &mut val_rng)?;
                Validation::Action(Box::new((batch, flow)))
            }
        });
        Ok(start)
    }

    fn step(
        &mut self,
        at: &StepAt<'_>,
        t: Self::Models,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Self::Models, StepOutput)> {
        let ctx = at.ctx;
        let (loss, terms) = match &self.policy_ad {
            None => {
                let batch = relevance_batch(
                    ctx,
                    &self.policy,
                    &self.spec,
                    at.frames,
                    self.cache.as_ref(),
                    rng,
                )?;
                // A NaN or an infinity in the batch reaches the clean loss first; the ReLU and
                // the normalization of the targets would otherwise hide it.
                let clean = &batch.relevance.clean_loss;
                let clean: f32 = clean.iter().sum::<f32>() / clean.len() as f32;
                at.finite("clean action loss", clean)?;
                let targets = gaze_targets(&batch.relevance, &self.spec)?;
                let (candidate_floor, camera_floor) = targets.entropy_floors();
                let out = gaze_loss_on(
                    &t.model,
                    &self.spec,
                    &batch,
                    &targets,
                    self.camera_mass_weight,
                )?;
                let terms = MetricLine {
                    candidate_term: Some(f64::from(ScalarF32::into_scalar_f32(out.candidate_term))),
                    camera_term: Some(f64::from(ScalarF32::into_scalar_f32(out.camera_term))),
                    candidate_floor: Some(candidate_floor),
                    camera_floor: Some(camera_floor),
                    clean_action_loss: Some(f64::from(clean)),
                    ..MetricLine::default()
                };
                (out.loss, terms)
            }
            Some(p) => {
                let batch = ctx.data.batch(at.frames, &ctx.device.clone().autodiff())?;
                let flow = FlowSample::draw(batch.actions.clone(), &ctx.cfg.policy, rng)?;
                let (loss, entropy) =
                    action_only_loss(&t.model, &self.policy, p, &batch.obs, &flow)?;
                let terms = MetricLine {
                    gaze_entropy: Some(f64::from(entropy)),
                    ..MetricLine::default()
                };
                (loss, terms)
            }
        };
        let value = ScalarF32::into_scalar_f32(loss.clone());
        at.finite("gaze loss", value)?;
        let grads = GradientsParams::from_grads(loss.backward(), &t.model);
        let (t, u) = t.update(grads, at.step, &self.optim);
        Ok((
            t,
            StepOutput {
                loss: value,
                line: MetricLine {
                    lr: Some(u.lr),
                    grad_norm: Some(u.grad_norm),
                    ..terms
                },
                message: format!("gaze loss {value:.4}"),
            },
        ))
    }

    fn validate(&self, _ctx: &TrainContext, t: &Self::Models) -> Result<Validated> {
        let head = t.model.valid();
        let mut sgt = None;
        let loss = match &self.val {
            Some(Validation::Relevance(b)) => {
                sgt = head_sgt(&head, b, &self.val_masks)?;
                ScalarF32::into_scalar_f32(
                    gaze_loss(&head, &self.spec, b, self.camera_mass_weight)?.loss,
                )
            }
            // All on the inference device: no graph.
            Some(Validation::Action(batch)) => ScalarF32::into_scalar_f32(
                action_only_loss(&head, &self.policy, &self.policy, &batch.0.obs, &batch.1)?.0,
            ),
            None => f32::NAN,
        };
        Ok(Validated { sgt, ..loss.into() })
    }

    fn save_resume(
        &self,
        ctx: &TrainContext,
        t: &Self::Models,
        state: &TrainerState,
        slot: char,
    ) -> Result<()> {
        t.save_resume(ctx, &GazeSaver, state, slot)
    }

    fn save_output(
        &self,
        ctx: &TrainContext,
        t: &Self::Models,
        state: &TrainerState,
    ) -> Result<()> {
        t.save_output(ctx, &self.stage.output(), &GazeSaver, state)
    }
}
