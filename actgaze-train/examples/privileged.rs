//! Rung 2 of the learning ladder: the same flow-matching action expert, trained on the same
//! demonstrations with the same recipe, but fed the robot state and the simulator's true object
//! and target poses instead of images. If it cannot act, the action expert and its training
//! recipe are the bottleneck, not perception.
//!
//! ```text
//! cargo run --release -p actgaze-train --example privileged -- \
//!     [--config configs/quick.toml] [--task straw|all] [--steps N] [--lr X] [--batch B] \
//!     [--episodes E] [--features privileged|state] [--seed-start S[,S...]] \
//!     [--sampling SCALE:EXECUTE[:fixed],...]
//! ```
//!
//! `--seed-start` picks the first of `--episodes` seeds, a comma list evaluates each range in
//! turn (the config's `eval.seed_start` by default; the development seeds start at 2000000). `--sampling` evaluates the one trained expert once per
//! entry: the initial flow noise scaled by `SCALE` (1 is the sampler's own draw, 0 the
//! deterministic flow from zero), `EXECUTE` actions of each chunk executed before the next
//! replan, and with `fixed` one noise draw per episode reused at every replan instead of a fresh
//! draw per chunk. The default is the config's: `1:<policy.execute_steps>`.
//!
//! `--features state` is the control: the robot state alone, which cannot know where the object
//! is and should fail. Defaults come from the config (`[stage1.optim]`, `eval.episodes`,
//! `eval.seed_start`). The vision tokens are zeros (the ViT is not run), so a step costs the
//! expert's and the prefix keys' share of a Stage I step.

use std::path::PathBuf;
use std::time::Instant;

use actgaze_core::config::{ABSOLUTE_DIMS, ActionSpace};
use actgaze_core::{
    Condition, CoreError, ExperimentConfig, NormKind, Normalizer, PATCHES_PER_VIEW, TaskName,
};
use actgaze_policy::{
    ActionQueue, FlowSample, PolicyNet, PolicyNetConfig, TokenObservation, sample_noise,
};
use actgaze_sim::{ACTION_DIM, Episode, Outcome, STATE_DIM, dataset::eval_seeds};
use actgaze_train::data::{DemoData, FrameRef, dataset_dir, ensure_dataset, replay_demos};
use actgaze_train::grads::clip_global_norm;
use actgaze_train::schedule::learning_rate;
use actgaze_train::stage_loop::make_optimizer;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use clap::{Parser, ValueEnum};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Privileged features: grasp point (3), object yaw, object tip (3), target entry (3), target
/// yaw, holding flag.
const PRIV_DIM: usize = 12;

fn privileged(ep: &Episode) -> [f32; PRIV_DIM] {
    let (g, tip, l) = (ep.grasp_point(), ep.tip(), ep.layout());
    [
        g.x,
        g.y,
        g.z,
        ep.object_yaw(),
        tip.x,
        tip.y,
        tip.z,
        l.entry.x,
        l.entry.y,
        l.entry.z,
        l.target_yaw,
        f32::from(u8::from(ep.holding())),
    ]
}

/// What the expert is fed besides the instruction.
#[derive(Debug, Clone, Copy, PartialEq, ValueEnum)]
enum Features {
    /// The robot state and the simulator's true object and target poses.
    Privileged,
    /// The robot state alone: the control, which cannot know where the object is.
    State,
}

fn features(ep: &Episode, which: Features) -> Vec<f32> {
    let mut f = ep.state().to_vec();
    if which == Features::Privileged {
        f.extend_from_slice(&privileged(ep));
    }
    f
}

/// Rung 2 of the learning ladder: the flow-matching action expert trained and evaluated on the
/// robot state and the simulator's true poses instead of images.
#[derive(Debug, Parser)]
struct Args {
    /// The experiment config.
    #[arg(long, default_value = "configs/quick.toml")]
    config: PathBuf,
    /// The task trained and evaluated, or `all` for each task in turn.
    #[arg(long = "task", value_name = "TASK|all", default_value = "straw")]
    tasks: Tasks,
    /// Training steps, in place of `[stage1.optim]`'s.
    #[arg(long, value_name = "N")]
    steps: Option<usize>,
    /// Learning rate, in place of `[stage1.optim]`'s.
    #[arg(long, value_name = "X")]
    lr: Option<f64>,
    /// Batch size, in place of `[stage1.optim]`'s.
    #[arg(long, value_name = "B")]
    batch: Option<usize>,
    /// Evaluation episodes per seed range, in place of `eval.episodes`.
    #[arg(long, value_name = "E")]
    episodes: Option<usize>,
    /// The features fed to the expert.
    #[arg(long, value_enum, default_value_t = Features::Privileged)]
    features: Features,
    /// First seed of each evaluated range, comma separated (default `eval.seed_start`; the
    /// development seeds start at 2000000).
    #[arg(long = "seed-start", value_name = "S", value_delimiter = ',')]
    seed_starts: Vec<u64>,
    /// How the trained expert is sampled, one evaluation per entry, comma separated (default
    /// `1:<policy.execute_steps>`).
    #[arg(long, value_name = "SCALE:EXECUTE[:fixed]", value_delimiter = ',')]
    sampling: Vec<Sampling>,
}

/// The tasks of `--task`: one, or all of them.
#[derive(Debug, Clone, Copy)]
enum Tasks {
    /// One task.
    One(TaskName),
    /// Every task, in `TaskName::ALL`'s order.
    All,
}

impl Tasks {
    /// The tasks, in the order they run.
    fn names(self) -> Vec<TaskName> {
        match self {
            Tasks::One(task) => vec![task],
            Tasks::All => TaskName::ALL.to_vec(),
        }
    }
}

impl std::str::FromStr for Tasks {
    type Err = CoreError;
    fn from_str(s: &str) -> Result<Self, CoreError> {
        if s == "all" {
            return Ok(Tasks::All);
        }
        s.parse().map(Tasks::One)
    }
}

/// How chunks are drawn from the trained expert at evaluation.
#[derive(Clone, Copy, Debug)]
struct Sampling {
    /// Scale of the initial flow noise.
    scale: f32,
    /// Actions executed per chunk.
    execute: usize,
    /// One noise draw per episode, reused at every replan.
    fixed: bool,
}

impl std::str::FromStr for Sampling {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let parts: Vec<&str> = s.split(':').collect();
        let bad = || format!("{s}: expected SCALE:EXECUTE[:fixed]");
        if !(2..=3).contains(&parts.len()) || parts.get(2).is_some_and(|p| *p != "fixed") {
            return Err(bad());
        }
        Ok(Sampling {
            scale: parts[0].parse().map_err(|_| bad())?,
            execute: parts[1].parse().map_err(|_| bad())?,
            fixed: parts.len() == 3,
        })
    }
}

impl std::fmt::Display for Sampling {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let fixed = if self.fixed { ", fixed noise" } else { "" };
        write!(f, "noise x{}, execute {}{fixed}", self.scale, self.execute)
    }
}

/// Per-frame features of every demonstration, replayed from the recorded expert.
fn demo_features(
    data: &DemoData,
    cfg: &ExperimentConfig,
    which: Features,
) -> actgaze_train::Result<Vec<Vec<Vec<f32>>>> {
    let dir = dataset_dir(cfg, data.dataset.task);
    replay_demos(&data.dataset, &dir, |ep| features(ep, which))
}

struct Trained {
    net: PolicyNet,
    state_norm: Normalizer,
    val: f32,
}

fn token_obs(
    rows: &[Vec<f32>],
    norm: &Normalizer,
    language: &actgaze_policy::LanguageTokens,
    cfg: &PolicyNetConfig,
    device: &Device,
) -> TokenObservation {
    let b = rows.len();
    let s = norm.dims();
    let mut state = Vec::with_capacity(b * s);
    for r in rows {
        let mut r = r.clone();
        norm.normalize(&mut r);
        state.extend(r);
    }
    let tokens = cfg.views * PATCHES_PER_VIEW;
    TokenObservation {
        vision_tokens: Tensor::zeros([b, tokens, cfg.vision.d_model], device),
        state: Tensor::from_data(TensorData::new(state, [b, s]), device),
        language: actgaze_policy::LanguageTokens {
            ids: language.ids.clone().narrow(0, 0, b),
            padding: language.padding.clone().narrow(0, 0, b),
        },
    }
}

fn train(
    cfg: &ExperimentConfig,
    data: &DemoData,
    feats: &[Vec<Vec<f32>>],
    device: &Device,
) -> Result<Trained, Box<dyn std::error::Error>> {
    let optim_cfg = &cfg.stage1.optim;
    let rows: Vec<Vec<f32>> = feats.iter().flatten().cloned().collect();
    let dim = rows[0].len();
    let state_norm = Normalizer::fit(NormKind::ZScore, &rows, dim)?;
    let net_cfg =
        PolicyNetConfig::from_experiment(cfg, 3, dim, ACTION_DIM, data.tokenizer.vocab_size());
    let train_device = device.clone().autodiff();
    let mut net =
        actgaze_vision::init_seeded(&train_device, cfg.seed.wrapping_add(1), |d| net_cfg.init(d))?
            .with_kernels(cfg.kernels);
    let mut optim = make_optimizer(optim_cfg);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(1));
    let b = optim_cfg.batch_size;
    let instr = vec![data.dataset.instruction.as_str(); b.max(64)];
    let lang = data.tokenizer.encode_batch(&instr, &train_device);
    let lang_eval = data.tokenizer.encode_batch(&instr, device);
    let chunk = |frames: &[FrameRef], dev: &Device| {
        let a: Vec<f32> = frames.iter().flat_map(|&f| data.action_chunk(f)).collect();
        Tensor::<3>::from_data(
            TensorData::new(a, [frames.len(), data.chunk, ACTION_DIM]),
            dev,
        )
    };
    let rows_of = |frames: &[FrameRef]| -> Vec<Vec<f32>> {
        frames
            .iter()
            .map(|f| feats[f.episode][f.t].clone())
            .collect()
    };
    let val_frames = data.val_subset(256);
    let validate = |net: &PolicyNet| -> Result<f32, Box<dyn std::error::Error>> {
        let net = net.valid();
        let mut vrng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5EED_0000_0000_0001);
        let mut total = 0.0f64;
        for c in val_frames.chunks(64) {
            let obs = token_obs(&rows_of(c), &state_norm, &lang_eval, &net_cfg, device);
            let flow = FlowSample::draw(chunk(c, device), &cfg.policy, &mut vrng)?;
            let l = net.loss(&obs, &flow)?;
            total += l
                .per_sample
                .try_into_vec_as::<f32>()
                .expect("f32")
                .iter()
                .map(|&v| f64::from(v))
                .sum::<f64>();
        }
        Ok((total / val_frames.len().max(1) as f64) as f32)
    };
    let started = Instant::now();
    let mut val = f32::NAN;
    for step in 0..optim_cfg.steps {
        let frames = data.sample_train(b, &mut rng);
        let obs = token_obs(
            &rows_of(&frames),
            &state_norm,
            &lang,
            &net_cfg,
            &train_device,
        );
        let flow = FlowSample::draw(chunk(&frames, &train_device), &cfg.policy, &mut rng)?;
        let loss = net.loss(&obs, &flow)?.mean();
        let value = loss.clone().try_into_vec_as::<f32>().expect("f32 loss")[0];
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        let (grads, _) = clip_global_norm(&net, grads, optim_cfg.grad_clip);
        net = optim.step(learning_rate(step, optim_cfg), net, grads);
        if (step + 1) % optim_cfg.val_every == 0 || step + 1 == optim_cfg.steps {
            val = validate(&net)?;
            eprintln!(
                "  step {:5}: loss {value:.4}, val {val:.4} ({:.0} s)",
                step + 1,
                started.elapsed().as_secs_f64()
            );
        }
    }
    Ok(Trained {
        net: net.valid(),
        state_norm,
        val,
    })
}

fn evaluate(
    cfg: &ExperimentConfig,
    data: &DemoData,
    model: &Trained,
    which: Features,
    (seed_start, episodes): (u64, usize),
    sampling: Sampling,
    device: &Device,
) -> Result<Vec<Outcome>, Box<dyn std::error::Error>> {
    let task = data.dataset.task;
    let net_cfg = PolicyNetConfig::from_experiment(
        cfg,
        3,
        model.state_norm.dims(),
        ACTION_DIM,
        data.tokenizer.vocab_size(),
    );
    let seeds = eval_seeds(seed_start, episodes)?;
    let mut eps: Vec<Episode> = seeds
        .iter()
        .map(|&s| Episode::new(task, Condition::Clean, s, &cfg.sim))
        .collect();
    let instr = vec![data.dataset.instruction.as_str(); episodes];
    let lang = data.tokenizer.encode_batch(&instr, device);
    let mut queue = ActionQueue::new(sampling.execute);
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xE7A1);
    let (h, a) = (cfg.policy.chunk, ACTION_DIM);
    // Its own stream, so that fresh draws are the same with and without `fixed` entries.
    let mut fixed_rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xF1CE);
    let per_episode: Vec<Vec<f32>> = (0..episodes)
        .map(|_| sample_noise(h * a, &mut fixed_rng))
        .collect();
    while eps.iter().any(|e| !e.done()) {
        let rows: Vec<Vec<f32>> = eps.iter().map(|e| features(e, which)).collect();
        let actions = queue.next(eps.len(), |empty| {
            let sub: Vec<Vec<f32>> = empty.iter().map(|&i| rows[i].clone()).collect();
            let obs = token_obs(&sub, &model.state_norm, &lang, &net_cfg, device);
            let mut noise = if sampling.fixed {
                empty.iter().flat_map(|&i| per_episode[i].clone()).collect()
            } else {
                sample_noise(sub.len() * h * a, &mut rng)
            };
            noise.iter_mut().for_each(|x| *x *= sampling.scale);
            let noise = Tensor::<3>::from_data(TensorData::new(noise, [sub.len(), h, a]), device);
            let out = model.net.sample_from_tokens(&obs, noise)?;
            let mut v = out.actions.try_into_vec_as::<f32>().expect("f32");
            data.norm.action.denormalize(&mut v);
            if data.action_space == ActionSpace::Relative {
                for (c, &i) in v.chunks_mut(h * a).zip(empty) {
                    for step in c.chunks_mut(a) {
                        for (x, s) in step.iter_mut().zip(eps[i].state()).take(ABSOLUTE_DIMS) {
                            *x += s;
                        }
                    }
                }
            }
            Ok(v.chunks(h * a)
                .map(|c| c.chunks(a).map(<[f32]>::to_vec).collect())
                .collect())
        })?;
        for (ep, act) in eps.iter_mut().zip(actions) {
            if ep.done() {
                continue;
            }
            let mut cmd = [0.0f32; ACTION_DIM];
            cmd.copy_from_slice(&act);
            if data.action_space.is_target() {
                let s = ep.state();
                for (v, s) in cmd.iter_mut().zip(s).take(ABSOLUTE_DIMS) {
                    *v -= s;
                }
            }
            ep.step(&cmd);
        }
    }
    Ok(eps.iter().map(|e| e.diagnostics().outcome).collect())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args = Args::parse();
    let mut cfg = ExperimentConfig::load(&args.config)?;
    if let Some(s) = args.steps {
        cfg.stage1.optim.steps = s;
    }
    if let Some(lr) = args.lr {
        cfg.stage1.optim.lr = lr;
    }
    if let Some(b) = args.batch {
        cfg.stage1.optim.batch_size = b;
    }
    let episodes = args.episodes.unwrap_or(cfg.eval.episodes);
    let seed_starts = if args.seed_starts.is_empty() {
        vec![cfg.eval.seed_start]
    } else {
        args.seed_starts.clone()
    };
    let sampling = if args.sampling.is_empty() {
        vec![Sampling {
            scale: 1.0,
            execute: cfg.policy.execute_steps,
            fixed: false,
        }]
    } else {
        args.sampling.clone()
    };
    if let Some(s) = sampling
        .iter()
        .find(|s| !(1..=cfg.policy.chunk).contains(&s.execute))
    {
        return Err(format!(
            "--sampling [{s}]: EXECUTE must be in 1..={} (policy.chunk)",
            cfg.policy.chunk
        )
        .into());
    }
    let device = Device::flex();
    let label = match args.features {
        Features::Privileged => "state + true object/target poses",
        Features::State => "robot state only (control)",
    };
    println!(
        "rung 2 ({label}), {} steps at batch {}, lr {}, {} demos, execute {} of {}, {:?} actions",
        cfg.stage1.optim.steps,
        cfg.stage1.optim.batch_size,
        cfg.stage1.optim.lr,
        cfg.data.demos_per_task,
        cfg.policy.execute_steps,
        cfg.policy.chunk,
        cfg.policy.action_space,
    );
    for task in args.tasks.names() {
        let started = Instant::now();
        let dataset = ensure_dataset(&cfg, task, &dataset_dir(&cfg, task))?;
        let data = DemoData::new(dataset, &cfg);
        let feats = demo_features(&data, &cfg, args.features)?;
        debug_assert!(feats[0][0].len() >= STATE_DIM);
        let model = train(&cfg, &data, &feats, &device)?;
        println!(
            "{task}: trained, val {:.4}, {:.0} s",
            model.val,
            started.elapsed().as_secs_f64()
        );
        for (&seed_start, &s) in seed_starts
            .iter()
            .flat_map(|a| sampling.iter().map(move |s| (a, s)))
        {
            let started = Instant::now();
            let outcomes = evaluate(
                &cfg,
                &data,
                &model,
                args.features,
                (seed_start, episodes),
                s,
                &device,
            )?;
            let mut counts = std::collections::BTreeMap::<&str, usize>::new();
            for o in &outcomes {
                *counts.entry(o.as_str()).or_default() += 1;
            }
            let wins = counts.get(Outcome::Success.as_str()).copied().unwrap_or(0);
            println!(
                "{task} [{s}], seeds {seed_start}..: success {wins}/{episodes}, outcomes \
                 {counts:?}, {:.0} s",
                started.elapsed().as_secs_f64()
            );
        }
    }
    Ok(())
}
