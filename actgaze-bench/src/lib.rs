//! Speed measurement, shared by `cargo bench -p actgaze-bench --bench stages` and
//! `cargo xtask bench` so that both time the same code. An internal crate (not published): the
//! training crate's public API is training, not its benchmark harness.
//!
//! - [`Case`] and [`alternate`]: cases that are compared run in the same process, alternating in
//!   rounds (the starting case rotates every round) so that machine drift cancels; each is
//!   reported as its median per-iteration wall time ([`Timing`]), comparisons as ratios.
//! - [`Fixture`]: one experiment config made ready to time: a small demonstration dataset
//!   generated in memory, the network, a real training batch, its flow draw, the intervention
//!   spec and the gaze head config. Its methods return the timed steps: the Stage I step
//!   (forward, backward, global clip, AdamW), the Stage II step, a clean forward pass, the
//!   Stage III step with or without PCGrad, chunk inference with the prefix cached or
//!   recomputed, a data batch; [`matmul`] stands for the backend's peak.
//! - [`Fixture::relevance_parts`]: where the time of one relevance estimate goes.
//! - [`policy_config`] and [`param_table`]: the network of a config and its parameter names and
//!   shapes, which `xtask/tests/twin.rs` compares with the PyTorch twin (`bench/twin.py`).
//! - [`suite`]: all of `cargo xtask bench` behind its argument parsing and backend choice (every
//!   size's groups, the table, `bench.json`), with [`twin`], the PyTorch twin's process driver.
//!
//! The timed closures `expect` on errors: their inputs were built and checked by
//! [`Fixture::new`], so an error inside a timed step is a bug, not a bad input. Nothing here
//! asserts a time.

use std::time::Instant;

pub mod suite;
pub mod twin;

use actgaze_core::config::Kernels;
use actgaze_core::{ExperimentConfig, MultiViewImage};
use actgaze_gaze::{GazeHead, GazeHeadConfig};
use actgaze_policy::{FlowSample, PolicyNet, PolicyNetConfig, TokenObservation};
use actgaze_sim::{ACTION_DIM, Dataset, STATE_DIM};
use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Distribution, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use actgaze_train::VIEWS;
use actgaze_train::data::{DemoData, FrameRef, TrainBatch, task_tokenizer};
use actgaze_train::error::Result;
use actgaze_train::grads::clip_global_norm;
use actgaze_train::relevance::{
    EstimateOptions, InterventionSpec, Relevance, VariantPath, blurred_changes, blurred_views,
    estimate_with, masked_changes, sample_candidates, variant_losses,
};
use actgaze_train::schedule::learning_rate;
use actgaze_train::stage_loop::make_optimizer;
use actgaze_train::stage2::{RelevanceBatch, gaze_loss};
use actgaze_train::stage3::{Alignment, refine_grads};

/// Episodes of the in-memory demonstration dataset of a [`Fixture`].
pub const EPISODES: usize = 4;
/// Side of the square matmul that stands for the backend's peak.
pub const MATMUL_N: usize = 1024;

/// The median of `v` (NaN when empty).
pub fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// One value of a one-element tensor, read back to the host.
pub fn scalar(t: Tensor<1>) -> f32 {
    t.try_into_vec_as::<f32>().expect("f32 scalar")[0]
}

/// Waits for a tensor by reading one value of it back.
pub fn sync<const D: usize>(t: Tensor<D>) {
    let _ = scalar(t.sum());
}

type Runner<'a> = Box<dyn FnMut(usize) -> Vec<f64> + 'a>;

/// One timed case: runs `n` iterations and returns their seconds.
pub struct Case<'a> {
    name: String,
    run: Runner<'a>,
}

impl<'a> Case<'a> {
    /// A case whose iteration is one call of `run` (which waits for its result), timed here.
    pub fn new(name: impl Into<String>, mut run: impl FnMut() + 'a) -> Self {
        Case {
            name: name.into(),
            run: Box::new(move |n| {
                (0..n)
                    .map(|_| {
                        let t = Instant::now();
                        run();
                        t.elapsed().as_secs_f64()
                    })
                    .collect()
            }),
        }
    }

    /// A case that times itself: `run(n)` does `n` iterations and returns their seconds (for
    /// work in another process, such as the PyTorch twin, whose own clock excludes the pipe).
    /// An empty answer records no time (the case failed; its median is NaN).
    pub fn self_timed(name: impl Into<String>, run: impl FnMut(usize) -> Vec<f64> + 'a) -> Self {
        Case {
            name: name.into(),
            run: Box::new(run),
        }
    }
}

/// The times of one case.
#[derive(Debug, Clone, PartialEq)]
pub struct Timing {
    /// The case.
    pub name: String,
    /// Seconds of every measured iteration, in order.
    pub times_s: Vec<f64>,
}

impl Timing {
    /// Median seconds per iteration (NaN when nothing was measured).
    pub fn median(&self) -> f64 {
        median(&self.times_s)
    }

    /// Fastest iteration in seconds.
    pub fn min(&self) -> f64 {
        self.times_s.iter().copied().fold(f64::NAN, f64::min)
    }

    /// Slowest iteration in seconds.
    pub fn max(&self) -> f64 {
        self.times_s.iter().copied().fold(f64::NAN, f64::max)
    }
}

/// Runs every case once as warm-up, then `rounds` rounds of `iters` iterations of each case,
/// the starting case rotating every round; prints a summary of `group` to stderr. Returns the
/// times by case, in the order given.
pub fn alternate(
    group: &str,
    mut cases: Vec<Case<'_>>,
    rounds: usize,
    iters: usize,
) -> Vec<Timing> {
    let started = Instant::now();
    for case in &mut cases {
        let _ = (case.run)(1);
    }
    let n = cases.len();
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); n];
    for round in 0..rounds {
        for j in 0..n {
            let i = (round + j) % n;
            times[i].extend((cases[i].run)(iters));
        }
    }
    let timings: Vec<Timing> = cases
        .into_iter()
        .zip(times)
        .map(|(c, times_s)| Timing {
            name: c.name,
            times_s,
        })
        .collect();
    tracing::info!(
        "{group}: {rounds} rounds x {iters} iterations in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    for t in &timings {
        tracing::info!(
            "  {:<28} median {:>9.2} ms  (min {:.2}, max {:.2})",
            t.name,
            t.median() * 1e3,
            t.min() * 1e3,
            t.max() * 1e3
        );
    }
    timings
}

/// A `n x n` by `n x n` f32 matmul on `device` (one iteration of the peak case).
pub fn matmul(n: usize, device: &Device) -> impl FnMut() + use<> {
    let a = Tensor::<2>::random([n, n], Distribution::Default, device);
    let b = Tensor::<2>::random([n, n], Distribution::Default, device);
    move || sync(a.clone().matmul(b.clone()))
}

/// GFLOP/s of an `n^3` matmul that took `seconds`.
pub fn matmul_gflops(n: usize, seconds: f64) -> f64 {
    2.0 * (n as f64).powi(3) / seconds / 1e9
}

/// The policy network a run of `cfg` trains (as `TrainContext::policy_config` builds it: the
/// simulator's views, state and action sizes, the tokenizer over every task's instruction).
pub fn policy_config(cfg: &ExperimentConfig) -> PolicyNetConfig {
    PolicyNetConfig::from_experiment(
        cfg,
        VIEWS,
        STATE_DIM,
        ACTION_DIM,
        task_tokenizer(cfg.policy.max_language_tokens).vocab_size(),
    )
}

/// One parameter: its module path (`prefix.vit.blocks.0.qkv.weight`) and shape.
pub type ParamShape = (String, Vec<usize>);

#[derive(Default)]
struct Shapes {
    path: Vec<String>,
    out: Vec<ParamShape>,
}

impl ModuleVisitor for Shapes {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.out
            .push((self.path.join("."), param.val().dims().to_vec()));
    }
}

/// Every float parameter of `module` with its path and shape, in traversal order (the names
/// the safetensors checkpoints use; a `Linear` weight is `[d_in, d_out]`).
pub fn param_table<M: Module>(module: &M) -> Vec<ParamShape> {
    let mut v = Shapes::default();
    module.visit(&mut v);
    v.out
}

/// Median seconds of the parts of one relevance estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelevanceParts {
    /// A clean forward pass (`net.loss`) timed in the same rotation, the unit of the parts.
    pub clean_forward: f64,
    /// The clean vision tokens.
    pub clean_encode: f64,
    /// `V` masked views, encoded once each and spliced into the batch.
    pub masked: f64,
    /// The host blur of `V * K` blocks per frame.
    pub blur: f64,
    /// The `V * K` encodes of `B` blurred single views, spliced.
    pub blurred_encode: f64,
    /// One batched loss over all `1 + V + V * K` variants, by [`VariantPath::SplicedKeys`].
    pub variants_loss: f64,
    /// The same by [`VariantPath::FullPrefix`] (every variant's prefix re-encoded).
    pub variants_loss_full_prefix: f64,
}

/// One experiment config made ready to time (see the module docs).
pub struct Fixture {
    /// The experiment.
    pub cfg: ExperimentConfig,
    /// The in-memory demonstrations ([`EPISODES`] episodes of the config's task).
    pub data: DemoData,
    /// The network.
    pub net_cfg: PolicyNetConfig,
    /// The inference device.
    pub device: Device,
    /// The training device (`device.autodiff()`).
    pub train_device: Device,
    /// The initialized network on the training device.
    pub init: PolicyNet,
    /// The same network on the inference device (the frozen policy of Stages II and III).
    pub frozen: PolicyNet,
    /// The frames of the timed batch (`[stage1.optim] batch_size` of them).
    pub frames: Vec<FrameRef>,
    /// Their host images.
    pub images: Vec<MultiViewImage>,
    /// The batch on the training device.
    pub batch_train: TrainBatch,
    /// The batch on the inference device.
    pub batch_inf: TrainBatch,
    /// A flow draw for `batch_train`.
    pub flow_train: FlowSample,
    /// A flow draw for `batch_inf`.
    pub flow_inf: FlowSample,
    /// The frozen policy's vision tokens of `batch_inf`, as a run's token cache holds them once
    /// Stage I has drawn the frames (`actgaze_train::token_cache`).
    pub clean_tokens: Tensor<3>,
    /// Stage II's interventions.
    pub spec: InterventionSpec,
    /// The gaze head.
    pub head_cfg: GazeHeadConfig,
}

impl Fixture {
    /// Generates [`EPISODES`] demonstrations of `cfg.task` in memory and builds the network
    /// (seeded by `cfg.seed`) and one training batch of `[stage1.optim] batch_size` frames on
    /// `device`.
    ///
    /// # Errors
    /// Simulator, data, network or intervention-spec errors.
    pub fn new(cfg: ExperimentConfig, device: Device) -> Result<Self> {
        let dataset = Dataset::generate(cfg.task, EPISODES, cfg.seed, &cfg.sim, cfg.data.norm)?;
        let data = DemoData::new(dataset, &cfg);
        let net_cfg = PolicyNetConfig::from_experiment(
            &cfg,
            VIEWS,
            STATE_DIM,
            ACTION_DIM,
            data.tokenizer.vocab_size(),
        );
        let train_device = device.clone().autodiff();
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(0xBE4C));
        let init = actgaze_vision::init_seeded(&train_device, cfg.seed, |d| net_cfg.init(d))?
            .with_kernels(cfg.kernels);
        let frozen = init.valid();
        let frames = data.sample_train(cfg.stage1.optim.batch_size, &mut rng);
        let images = data.images(&frames)?;
        let batch_train = data.batch(&frames, &train_device)?;
        let batch_inf = data.batch(&frames, &device)?;
        let flow_train = FlowSample::draw(batch_train.actions.clone(), &cfg.policy, &mut rng)?;
        let flow_inf = FlowSample::draw(batch_inf.actions.clone(), &cfg.policy, &mut rng)?;
        let clean_tokens = frozen.encode_vision(batch_inf.obs.images.clone())?;
        let spec =
            InterventionSpec::from_config(&cfg.gaze, cfg.sim.image_side, data.mean_colour())?;
        let head_cfg =
            GazeHeadConfig::from_core(&cfg.gaze, cfg.vision.d_model, 2 * cfg.vision.d_model, VIEWS);
        Ok(Fixture {
            cfg,
            data,
            net_cfg,
            device,
            train_device,
            init,
            frozen,
            frames,
            images,
            batch_train,
            batch_inf,
            flow_train,
            flow_inf,
            clean_tokens,
            spec,
            head_cfg,
        })
    }

    /// Frames per training batch.
    pub fn batch_size(&self) -> usize {
        self.frames.len()
    }

    /// Parameters of the network.
    pub fn params(&self) -> usize {
        self.init.num_params()
    }

    /// Estimated GFLOP of one training step of the batch (forward + backward, 3x the forward).
    pub fn train_step_gflop(&self) -> f64 {
        self.net_cfg.flops().train_step as f64 * self.batch_size() as f64 / 1e9
    }

    /// A Stage I step as the trainer runs it: forward and backward over the config's
    /// `[stage1.optim] shards` micro-batches ([`actgaze_train::parallel::action_grads`]), the loss read
    /// back, global-norm clip, AdamW at the peak learning rate. Each returned closure trains its
    /// own copy of the network.
    pub fn stage1_step(&self) -> impl FnMut() + '_ {
        self.stage1_step_sharded(self.cfg.stage1.optim.shards)
    }

    /// [`Fixture::stage1_step`] with `shards` micro-batches (1 = the whole batch at once).
    pub fn stage1_step_sharded(&self, shards: usize) -> impl FnMut() + '_ {
        self.stage1_step_of(self.init.clone(), shards)
    }

    /// [`Fixture::stage1_step`] with the network's ops on `kernels` instead of the config's.
    pub fn stage1_step_with(&self, kernels: Kernels) -> impl FnMut() + '_ {
        let net = self.init.clone().with_kernels(kernels);
        self.stage1_step_of(net, self.cfg.stage1.optim.shards)
    }

    fn stage1_step_of(&self, mut net: PolicyNet, shards: usize) -> impl FnMut() + '_ {
        let o = &self.cfg.stage1.optim;
        let lr = learning_rate(o.warmup_steps, o);
        let mut optim = make_optimizer(o);
        move || {
            let (grads, _) = actgaze_train::parallel::action_grads(
                &net,
                &self.batch_train.obs,
                &self.flow_train,
                shards,
            )
            .expect("loss of the fixture's batch");
            let (grads, _) = clip_global_norm(&net, grads, o.grad_clip);
            net = optim.step(lr, net.clone(), grads);
        }
    }

    /// A Stage I step with the ViT frozen (`stage1.freeze_vision`), as [`Fixture::stage1_step`]
    /// otherwise: with `cached`, from the batch's vision tokens encoded once beforehand (what
    /// `actgaze_train::token_cache` gives every step after a frame's first), else from the
    /// images, the frozen ViT's forward pass at every step.
    ///
    /// # Errors
    /// ViT errors.
    pub fn stage1_frozen_step(&self, cached: bool) -> Result<impl FnMut() + '_> {
        let o = &self.cfg.stage1.optim;
        let lr = learning_rate(o.warmup_steps, o);
        let mut net = self.init.clone();
        net.prefix.vit = net.prefix.vit.no_grad();
        let mut optim = make_optimizer(o);
        let obs = &self.batch_train.obs;
        let tokens = if cached {
            let t = self
                .frozen
                .encode_vision(self.batch_inf.obs.images.clone())?;
            Some(TokenObservation {
                vision_tokens: t.to_device(&self.train_device),
                state: obs.state.clone(),
                language: obs.language.clone(),
            })
        } else {
            None
        };
        Ok(move || {
            let (grads, _) = match &tokens {
                Some(t) => {
                    actgaze_train::parallel::action_grads(&net, t, &self.flow_train, o.shards)
                }
                None => {
                    actgaze_train::parallel::action_grads(&net, obs, &self.flow_train, o.shards)
                }
            }
            .expect("loss of the fixture's batch");
            let (grads, _) = clip_global_norm(&net, grads, o.grad_clip);
            net = optim.step(lr, net.clone(), grads);
        })
    }

    /// One relevance estimate of the fixture's batch on the frozen policy under `spec`, with
    /// `spec.draws` fresh flow draws from `rng`; its clean tokens from [`Fixture::clean_tokens`]
    /// (as Stage II reads them from the run's token cache) when `cached`, else encoded.
    fn estimate_once(
        &self,
        spec: &InterventionSpec,
        rng: &mut ChaCha8Rng,
        cached: bool,
    ) -> Relevance {
        let flows = (0..spec.draws)
            .map(|_| FlowSample::draw(self.batch_inf.actions.clone(), &self.cfg.policy, rng))
            .collect::<std::result::Result<Vec<_>, _>>()
            .expect("flow draw of a validated config");
        let mut options = EstimateOptions::for_net(&self.frozen);
        if cached {
            options.clean_tokens = Some(self.clean_tokens.clone());
        }
        estimate_with(
            &self.frozen,
            &self.batch_inf.obs,
            &self.images,
            &flows,
            spec,
            rng,
            options,
        )
        .expect("relevance of the fixture's batch")
    }

    /// A clean forward pass (`net.loss` on the inference device).
    pub fn clean_forward(&self) -> impl FnMut() + '_ {
        self.clean_forward_with(self.cfg.kernels)
    }

    /// [`Fixture::clean_forward`] with the network's ops on `kernels`.
    pub fn clean_forward_with(&self, kernels: Kernels) -> impl FnMut() + '_ {
        let net = self.frozen.clone().with_kernels(kernels);
        move || {
            let out = net
                .loss(&self.batch_inf.obs, &self.flow_inf)
                .expect("loss of the fixture's batch");
            sync(out.per_sample);
        }
    }

    /// A Stage II step: the counterfactual relevance estimate on the frozen policy (with the
    /// context vector; the clean tokens from the run's token cache, as Stage II reads them), then
    /// the gaze head's forward, backward and step. Each call returns the seconds of its two
    /// parts, `(relevance estimate, head)`.
    ///
    /// # Errors
    /// Gaze head errors.
    pub fn stage2_step(&self) -> Result<impl FnMut() -> (f64, f64) + '_> {
        let o = &self.cfg.stage2.optim;
        let lr = learning_rate(o.warmup_steps, o);
        let weight = self.cfg.gaze.camera_mass_weight;
        let mut head =
            actgaze_vision::init_seeded(&self.train_device, self.cfg.seed.wrapping_add(20), |d| {
                self.head_cfg.init(d)
            })?;
        let mut optim = make_optimizer(o);
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed.wrapping_add(21));
        Ok(move || {
            let t0 = Instant::now();
            let relevance = self.estimate_once(&self.spec, &mut rng, true);
            let prefix = self
                .frozen
                .prefix_from_tokens(
                    &self
                        .batch_inf
                        .obs
                        .with_tokens(relevance.clean_tokens.clone()),
                )
                .expect("prefix of the fixture's batch");
            let rb = RelevanceBatch {
                relevance,
                context: prefix.context(),
            };
            sync(rb.context.clone());
            let t1 = Instant::now();
            let out = gaze_loss(&head, &self.spec, &rb, weight).expect("gaze loss");
            let _ = scalar(out.loss.clone());
            let grads = GradientsParams::from_grads(out.loss.backward(), &head);
            let (grads, _) = clip_global_norm(&head, grads, o.grad_clip);
            head = optim.step(lr, head.clone(), grads);
            ((t1 - t0).as_secs_f64(), t1.elapsed().as_secs_f64())
        })
    }

    /// One relevance estimate on the frozen policy, alone (no context vector, no gaze head),
    /// with `k` candidate blocks per view and `draws` flow draws in place of the config's, so
    /// that one workload can be timed at every preset (#16 set its goal at `k = 2, draws = 1`);
    /// the clean tokens from the token cache when `cached`, else encoded.
    ///
    /// # Errors
    /// Core errors when `k` exceeds the candidate set.
    pub fn relevance_estimate(
        &self,
        k: usize,
        draws: usize,
        cached: bool,
    ) -> Result<impl FnMut() + '_> {
        let spec = InterventionSpec {
            k,
            draws,
            ..self.spec.clone()
        };
        spec.candidates
            .sample(k, &mut ChaCha8Rng::seed_from_u64(0))?;
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed.wrapping_add(22));
        Ok(move || {
            let relevance = self.estimate_once(&spec, &mut rng, cached);
            sync(relevance.clean_tokens);
        })
    }

    /// A Stage III step (the alignment target `g_hat` from a freshly initialized, frozen gaze
    /// head; the gradient by PCGrad or by the plain sum; clip; AdamW). Each returned closure
    /// trains its own copy of the network.
    ///
    /// # Errors
    /// Gaze head errors.
    pub fn stage3_step(&self, pcgrad: bool) -> Result<impl FnMut() + '_> {
        let o = &self.cfg.stage3.optim;
        let lr = learning_rate(o.warmup_steps, o);
        let head: GazeHead =
            actgaze_vision::init_seeded(&self.device, self.cfg.seed.wrapping_add(30), |d| {
                self.head_cfg.init(d)
            })?;
        let align = Alignment {
            head,
            frozen: self.frozen.clone(),
            lambda: self.cfg.stage3.lambda_align(self.cfg.task),
            pcgrad,
        };
        let mut net = self.init.clone();
        let mut optim: ModuleOptimizer = make_optimizer(o);
        Ok(move || {
            let g_hat = align
                .g_hat(&self.batch_train.obs, None, &self.train_device)
                .expect("g_hat of the fixture's batch");
            let grads = refine_grads(
                &net,
                &self.batch_train.obs,
                &self.flow_train,
                g_hat,
                align.lambda,
                align.pcgrad,
                o.shards,
            )
            .expect("Stage III gradient")
            .grads;
            let (grads, _) = clip_global_norm(&net, grads, o.grad_clip);
            net = optim.step(lr, net.clone(), grads);
        })
    }

    /// Chunk inference (`inference_steps` Euler steps) of `batch` training frames with the
    /// prefix cached per chunk (`cached`) or recomputed every step.
    ///
    /// # Errors
    /// Data errors.
    pub fn sample(&self, batch: usize, cached: bool) -> Result<impl FnMut() + '_> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed.wrapping_add(40 + batch as u64));
        let frames = self.data.sample_train(batch, &mut rng);
        let b = self.data.batch(&frames, &self.device)?;
        let noise = Tensor::<3>::random(
            [batch, self.cfg.policy.chunk, ACTION_DIM],
            Distribution::Normal(0.0, 1.0),
            &self.device,
        );
        Ok(move || {
            let out = if cached {
                self.frozen.sample(&b.obs, noise.clone())
            } else {
                self.frozen.sample_uncached(&b.obs, noise.clone())
            }
            .expect("sample of the fixture's batch");
            sync(out.actions);
        })
    }

    /// A data batch: sample frames, decode them, upload (on the inference device).
    pub fn data_batch(&self) -> impl FnMut() + '_ {
        let mut rng = ChaCha8Rng::seed_from_u64(self.cfg.seed.wrapping_add(3));
        let n = self.batch_size();
        move || {
            let f = self.data.sample_train(n, &mut rng);
            let b = self
                .data
                .batch(&f, &self.device)
                .expect("batch of the fixture's data");
            sync(b.actions);
        }
    }

    /// Times the parts of `relevance::estimate` separately (alternating), with the functions it
    /// calls: the clean tokens; `V` masked views encoded once each; the host blur of `V * K`
    /// blocks per frame; their `V * K` encodes of `B` single views; one batched loss over all
    /// `1 + V + V * K` variants by each [`VariantPath`].
    ///
    /// # Errors
    /// Encoding or candidate-sampling errors.
    pub fn relevance_parts(&self, rounds: usize, iters: usize) -> Result<RelevanceParts> {
        let net = &self.frozen;
        let (spec, images, flow) = (&self.spec, &self.images, &self.flow_inf);
        let obs = &self.batch_inf.obs;
        let views = net.views();
        let [_, _, _, side, _] = obs.images.dims();
        let device = obs.images.device();
        let clean_tokens = net.encode_vision(obs.images.clone())?;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let sampled = sample_candidates(images.len(), views, spec, &mut rng)?;
        let blurred = blurred_views(images, &sampled, spec, views, &device)?;
        let mut changes = masked_changes(net, side, spec, &device)?;
        changes.extend(blurred_changes(net, &blurred)?);
        let flows = std::slice::from_ref(flow);
        let losses = |path| {
            variant_losses(
                net,
                obs,
                &clean_tokens,
                &changes,
                flows,
                path,
                spec.estimator,
            )
            .expect("variant losses")
        };
        let m: Vec<f64> = alternate(
            "relevance parts",
            vec![
                Case::new("clean forward", || {
                    sync(net.loss(obs, flow).expect("loss").per_sample);
                }),
                Case::new("clean encode_vision", || {
                    sync(net.encode_vision(obs.images.clone()).expect("encode"));
                }),
                Case::new("masked views", || {
                    for c in masked_changes(net, side, spec, &device).expect("masked views") {
                        sync(c.tokens);
                    }
                }),
                Case::new("host blur", || {
                    let _ = blurred_views(images, &sampled, spec, views, &device).expect("blur");
                }),
                Case::new("blurred views", || {
                    for c in blurred_changes(net, &blurred).expect("blurred views") {
                        sync(c.tokens);
                    }
                }),
                Case::new("variants loss, spliced keys", || {
                    let _ = losses(VariantPath::SplicedKeys);
                }),
                Case::new("variants loss, full prefix", || {
                    let _ = losses(VariantPath::FullPrefix);
                }),
            ],
            rounds,
            iters,
        )
        .iter()
        .map(Timing::median)
        .collect();
        Ok(RelevanceParts {
            clean_forward: m[0],
            clean_encode: m[1],
            masked: m[2],
            blur: m[3],
            blurred_encode: m[4],
            variants_loss: m[5],
            variants_loss_full_prefix: m[6],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn medians_of_odd_even_and_empty_samples() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&[]).is_nan());
    }

    #[test]
    fn alternate_rotates_the_first_case_and_keeps_every_time() {
        use std::cell::RefCell;
        let order = RefCell::new(Vec::new());
        let cases = vec![
            Case::self_timed("a", |n| {
                order.borrow_mut().push('a');
                vec![1.0; n]
            }),
            Case::self_timed("b", |n| {
                order.borrow_mut().push('b');
                vec![2.0; n]
            }),
        ];
        let t = alternate("test", cases, 3, 2);
        // Warm-up a, b; then rounds ab, ba, ab.
        assert_eq!(
            order.into_inner(),
            vec!['a', 'b', 'a', 'b', 'b', 'a', 'a', 'b']
        );
        assert_eq!(t[0].times_s, vec![1.0; 6]);
        assert_eq!(t[1].median(), 2.0);
        assert_eq!(t[1].name, "b");
    }

    #[test]
    fn the_parameter_table_names_nested_modules_and_vec_items() {
        let device = Device::flex();
        let cfg = ExperimentConfig::default();
        let net = policy_config(&cfg)
            .init(&device)
            .expect("default config is valid");
        let table = param_table(&net);
        let total: usize = table.iter().map(|(_, s)| s.iter().product::<usize>()).sum();
        assert_eq!(total, net.num_params());
        let d = cfg.vision.d_model;
        assert!(table.contains(&("prefix.vit.blocks.0.qkv.weight".into(), vec![d, 3 * d])));
        assert!(table.contains(&(
            "expert.norm_out.gamma".into(),
            vec![cfg.policy.expert_d_model]
        )));
    }
}
