//! `cargo xtask bench`: the speed ratios (Rust against the PyTorch twin, Stage II against a clean
//! forward, fused against decomposed kernels, ...), measured in one process. The command line
//! parses the arguments into [`Options`], picks the backend ([`Backend`]) and calls [`run`].
//!
//! For every size (`quick`: `configs/quick.toml`; `probe`: `configs/bench-probe.toml`; `paper`:
//! `configs/paper.toml`, for a GPU), on a
//! [`Fixture`] of that config (real demonstration frames generated in memory):
//!
//! - the Rust Stage I training step against the PyTorch twin's ([`Twin`], `bench/twin.py serve`,
//!   a persistent subprocess that times its own steps, so each round times Rust and torch back to
//!   back), with the same batch and thread count;
//! - the training step's achieved GFLOP/s against a 1024^3 matmul on the same backend;
//! - the Stage II step (and its relevance estimate) against a clean forward pass;
//! - the training step and the clean forward with the fused kernels against burn's ops;
//! - the training step with the ViT frozen from cached vision tokens against from the images;
//! - the Stage III step with PCGrad against the plain sum;
//! - chunk inference at batch 1 with the prefix recomputed every step against cached;
//!
//! and once, the simulator's three-view frames per second (one thread and the whole pool).
//! Every comparison is one [`alternate`] group: the cases alternate in rounds, the first case
//! rotating, and medians are compared; the same code as `cargo bench -p actgaze-bench --bench
//! stages`. Writes `bench.json` atomically and prints a table with the machine. A missing or
//! failing twin is reported (with the reason) and the rest still runs.

use std::path::{Path, PathBuf};
use std::time::Instant;

use actgaze_core::ExperimentConfig;
use actgaze_core::config::Kernels;
use actgaze_core::config::SimConfig;
use actgaze_sim::aligned_episodes;
use burn::tensor::Device;
use rayon::prelude::*;
use serde_json::{Value, json};

use crate::twin::Twin;
use crate::{Case, Fixture, MATMUL_N, Timing, alternate, matmul, matmul_gflops, median};

/// Episodes whose frames the simulator case renders per iteration.
const SIM_EPISODES: usize = 16;

/// The relevance workload timed at every size whatever its config says: `K` candidate blocks
/// per view and `M` flow draws of the quick preset when #16 set its goal (the probe config's
/// `[gaze]` still), so the ratio compares across presets and over time.
const FIXED_K: usize = 2;
const FIXED_DRAWS: usize = 1;

/// Why the benchmark stopped (a twin that cannot run is a result, not an error).
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// [`Options`] that ask for nothing to measure.
    #[error("{0}")]
    Options(&'static str),
    /// A config that cannot be loaded, or a `bench.json` that cannot be written.
    #[error(transparent)]
    Core(#[from] actgaze_core::CoreError),
    /// A [`Fixture`] that cannot be built for a size.
    #[error("preparing the {size} size")]
    Fixture {
        /// The size's name.
        size: &'static str,
        /// What failed.
        #[source]
        source: actgaze_train::TrainError,
    },
    /// A timed step that cannot be set up (gaze head, data).
    #[error(transparent)]
    Train(#[from] actgaze_train::TrainError),
}

/// The backend the command line selected, and what it prints and records about it.
#[derive(Debug, Clone)]
pub struct Backend {
    /// The inference device (`.autodiff()` gives the training device).
    pub device: Device,
    /// `flex` or `wgpu` (`wgpu` runs the twin on `cuda`).
    pub name: &'static str,
    /// Device description, recorded in `bench.json`.
    pub description: String,
    /// Worker threads of the host pool, the twin's thread count.
    pub threads: usize,
    /// The line the command line printed before it worked, repeated above the table.
    pub banner: String,
}

/// A model size of the benchmark.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Size {
    /// The quick preset (`configs/quick.toml`).
    Quick,
    /// The small probe model (`configs/bench-probe.toml`).
    Probe,
    /// The paper's settings (`configs/paper.toml`: 224-px views): for a GPU, far too slow on a
    /// laptop CPU.
    Paper,
}

impl Size {
    /// `quick` or `probe`, as `bench.json` and the table name it.
    pub fn name(self) -> &'static str {
        match self {
            Size::Quick => "quick",
            Size::Probe => "probe",
            Size::Paper => "paper",
        }
    }

    /// The config file, relative to the workspace root.
    pub fn config(self) -> &'static str {
        match self {
            Size::Quick => "configs/quick.toml",
            Size::Probe => "configs/bench-probe.toml",
            Size::Paper => "configs/paper.toml",
        }
    }
}

/// What `cargo xtask bench` was asked for.
#[derive(Debug, Clone)]
pub struct Options {
    /// Where `bench.json` goes.
    pub out: PathBuf,
    /// Rounds of every group.
    pub rounds: usize,
    /// Iterations of every case per round.
    pub iters: usize,
    /// The sizes, in order.
    pub sizes: Vec<Size>,
    /// Run the PyTorch twin.
    pub twin: bool,
}

/// How the twin fared at one size.
enum TwinOutcome {
    /// Not asked for (`--no-twin`).
    Off,
    /// Could not start or failed while timing, with the reason.
    Failed(String),
    /// Timed; its `ready` line.
    Ran(Value),
}

/// The results of one size.
struct SizeResult {
    size: Size,
    batch: usize,
    params: usize,
    twin_params: Option<u64>,
    twin: TwinOutcome,
    /// Median seconds: Rust training step (against the twin), twin step.
    step: f64,
    twin_step: f64,
    /// Median seconds: Rust training step (against the matmul), the matmul.
    step_peak: f64,
    matmul: f64,
    train_gflop: f64,
    stage2: f64,
    relevance: f64,
    clean_forward: f64,
    /// Median seconds: the relevance estimate alone at [`FIXED_K`] and [`FIXED_DRAWS`], its clean
    /// tokens encoded and read from the token cache, and the clean forward timed beside them.
    relevance_fixed: f64,
    relevance_fixed_cached: f64,
    clean_forward_fixed: f64,
    stage3_pcgrad: f64,
    stage3_plain: f64,
    inference_cached: f64,
    inference_uncached: f64,
    /// Median seconds: the training step and the clean forward with fused and with decomposed
    /// kernels (one group each).
    step_fused: f64,
    step_decomposed: f64,
    forward_fused: f64,
    forward_decomposed: f64,
    /// Median seconds: the training step with the ViT frozen, from cached vision tokens and
    /// from the images.
    frozen_cached: f64,
    frozen_images: f64,
}

impl SizeResult {
    fn gflops(&self) -> f64 {
        self.train_gflop / self.step_peak
    }

    fn matmul_gflops(&self) -> f64 {
        matmul_gflops(MATMUL_N, self.matmul)
    }

    fn ratios(&self) -> Value {
        json!({
            "rust_over_torch_train_step": self.step / self.twin_step,
            "train_step_percent_of_matmul_gflops": 100.0 * self.gflops() / self.matmul_gflops(),
            "stage2_step_over_clean_forward": self.stage2 / self.clean_forward,
            "stage2_relevance_over_clean_forward": self.relevance / self.clean_forward,
            "relevance_k2_m1_over_clean_forward": self.relevance_fixed / self.clean_forward_fixed,
            "relevance_k2_m1_cached_clean_over_clean_forward":
                self.relevance_fixed_cached / self.clean_forward_fixed,
            "stage3_pcgrad_over_plain": self.stage3_pcgrad / self.stage3_plain,
            "inference_uncached_over_cached": self.inference_uncached / self.inference_cached,
            "train_step_fused_over_decomposed": self.step_fused / self.step_decomposed,
            "clean_forward_fused_over_decomposed": self.forward_fused / self.forward_decomposed,
            "frozen_vit_step_cached_over_images": self.frozen_cached / self.frozen_images,
        })
    }

    fn json(&self) -> Value {
        let ms = |s: f64| s * 1e3;
        let twin = match &self.twin {
            TwinOutcome::Off => json!({"status": "off", "reason": "--no-twin"}),
            TwinOutcome::Failed(why) => json!({"status": "skipped", "reason": why}),
            TwinOutcome::Ran(info) => json!({"status": "ran", "info": info}),
        };
        json!({
            "config": self.size.config(),
            "batch": self.batch,
            "params": {"rust": self.params, "twin": self.twin_params},
            "twin": twin,
            "train_step_gflop": self.train_gflop,
            "ms": {
                "rust_train_step": ms(self.step),
                "twin_train_step": ms(self.twin_step),
                "rust_train_step_beside_matmul": ms(self.step_peak),
                "matmul_1024": ms(self.matmul),
                "stage2_step": ms(self.stage2),
                "stage2_relevance": ms(self.relevance),
                "clean_forward": ms(self.clean_forward),
                "relevance_k2_m1": ms(self.relevance_fixed),
                "relevance_k2_m1_cached_clean": ms(self.relevance_fixed_cached),
                "clean_forward_beside_k2_m1": ms(self.clean_forward_fixed),
                "stage3_pcgrad": ms(self.stage3_pcgrad),
                "stage3_plain": ms(self.stage3_plain),
                "inference_b1_cached": ms(self.inference_cached),
                "inference_b1_uncached": ms(self.inference_uncached),
                "train_step_fused": ms(self.step_fused),
                "train_step_decomposed": ms(self.step_decomposed),
                "clean_forward_fused": ms(self.forward_fused),
                "clean_forward_decomposed": ms(self.forward_decomposed),
                "frozen_vit_step_cached_tokens": ms(self.frozen_cached),
                "frozen_vit_step_images": ms(self.frozen_images),
            },
            "gflops": {"train_step": self.gflops(), "matmul_1024": self.matmul_gflops()},
            "ratios": self.ratios(),
        })
    }
}

fn medians(t: &[Timing]) -> Vec<f64> {
    t.iter().map(Timing::median).collect()
}

/// Every measurement of one size.
fn bench_size(
    size: Size,
    root: &Path,
    opts: &Options,
    selected: &Backend,
) -> Result<SizeResult, BenchError> {
    let path = root.join(size.config());
    let cfg = ExperimentConfig::load(&path)?;
    let started = Instant::now();
    let fx = Fixture::new(cfg, selected.device.clone()).map_err(|source| BenchError::Fixture {
        size: size.name(),
        source,
    })?;
    tracing::info!(
        "{}: {} parameters, batch {}, fixture ready in {:.1} s",
        size.name(),
        fx.params(),
        fx.batch_size(),
        started.elapsed().as_secs_f64()
    );
    let (rounds, iters) = (opts.rounds, opts.iters);

    // The training step against the twin.
    let twin_device = if selected.name == "wgpu" {
        "cuda"
    } else {
        "cpu"
    };
    let mut outcome = TwinOutcome::Off;
    let mut twin = None;
    if opts.twin {
        match Twin::start(root, &path, fx.batch_size(), selected.threads, twin_device) {
            Ok(t) => twin = Some(t),
            Err(why) => {
                tracing::warn!("twin skipped: {why}");
                outcome = TwinOutcome::Failed(why);
            }
        }
    }
    let twin_params = twin
        .as_ref()
        .and_then(|t| t.info.get("params").and_then(Value::as_u64));
    let mut versus = None;
    if let Some(t) = twin.as_mut() {
        let m = medians(&alternate(
            &format!("{}: training step, Rust vs PyTorch", size.name()),
            vec![
                Case::new("Rust step", fx.stage1_step()),
                Case::self_timed("PyTorch twin step", |n| t.steps(n)),
            ],
            rounds,
            iters,
        ));
        outcome = match t.error.take() {
            Some(why) => TwinOutcome::Failed(why),
            None => TwinOutcome::Ran(t.info.clone()),
        };
        versus = Some((m[0], m[1]));
    }
    // The twin process ends here, before the Rust-only groups.
    drop(twin);
    let mut result = finish(size, &fx, outcome, versus, rounds, iters, selected)?;
    result.twin_params = twin_params;
    Ok(result)
}

/// The measurements of a size other than the twin's (`versus`: the Rust and twin medians
/// when the twin group ran).
fn finish(
    size: Size,
    fx: &Fixture,
    twin: TwinOutcome,
    versus: Option<(f64, f64)>,
    rounds: usize,
    iters: usize,
    selected: &Backend,
) -> Result<SizeResult, BenchError> {
    let name = size.name();
    let peak = medians(&alternate(
        &format!("{name}: training step vs matmul {MATMUL_N}^3"),
        vec![
            Case::new("Rust step", fx.stage1_step()),
            Case::new("matmul", matmul(MATMUL_N, &selected.device)),
        ],
        rounds,
        iters,
    ));
    let (step, twin_step) = versus.unwrap_or((peak[0], f64::NAN));

    let (kernel_step, kernel_forward) = kernel_groups(name, fx, rounds, iters);

    // The ViT frozen (`stage1.freeze_vision`): vision tokens from the cache against the ViT's
    // forward pass at every step.
    let frozen = medians(&alternate(
        &format!("{name}: training step with the ViT frozen, cached tokens vs images"),
        vec![
            Case::new("cached tokens", fx.stage1_frozen_step(true)?),
            Case::new("images", fx.stage1_frozen_step(false)?),
        ],
        rounds,
        iters,
    ));

    let (s2, relevance) = stage2_group(name, fx, rounds, iters)?;
    let fixed = relevance_fixed_group(name, fx, rounds, iters)?;

    let s3 = medians(&alternate(
        &format!("{name}: Stage III step, PCGrad vs plain sum"),
        vec![
            Case::new("PCGrad", fx.stage3_step(true)?),
            Case::new("plain sum", fx.stage3_step(false)?),
        ],
        rounds,
        iters,
    ));
    let inf = medians(&alternate(
        &format!("{name}: inference chunk at batch 1, cached vs recomputed prefix"),
        vec![
            Case::new("cached prefix", fx.sample(1, true)?),
            Case::new("recomputed prefix", fx.sample(1, false)?),
        ],
        rounds,
        iters + 1,
    ));
    Ok(SizeResult {
        size,
        batch: fx.batch_size(),
        params: fx.params(),
        twin_params: None,
        twin,
        step,
        twin_step,
        step_peak: peak[0],
        matmul: peak[1],
        train_gflop: fx.train_step_gflop(),
        stage2: s2[0],
        relevance,
        clean_forward: s2[1],
        relevance_fixed: fixed[0],
        relevance_fixed_cached: fixed[1],
        clean_forward_fixed: fixed[2],
        stage3_pcgrad: s3[0],
        stage3_plain: s3[1],
        inference_cached: inf[0],
        inference_uncached: inf[1],
        step_fused: kernel_step[0],
        step_decomposed: kernel_step[1],
        forward_fused: kernel_forward[0],
        forward_decomposed: kernel_forward[1],
        frozen_cached: frozen[0],
        frozen_images: frozen[1],
    })
}

/// Fused against decomposed kernels (attention, softmax, LayerNorm, GELU), one network each:
/// the medians of the training step's group and of the clean forward's, fused first.
fn kernel_groups(name: &str, fx: &Fixture, rounds: usize, iters: usize) -> (Vec<f64>, Vec<f64>) {
    let kernel_step = medians(&alternate(
        &format!("{name}: training step, fused vs decomposed kernels"),
        vec![
            Case::new(Kernels::Fused.as_str(), fx.stage1_step_with(Kernels::Fused)),
            Case::new(
                Kernels::Decomposed.as_str(),
                fx.stage1_step_with(Kernels::Decomposed),
            ),
        ],
        rounds,
        iters,
    ));
    let kernel_forward = medians(&alternate(
        &format!("{name}: clean forward, fused vs decomposed kernels"),
        vec![
            Case::new(
                Kernels::Fused.as_str(),
                fx.clean_forward_with(Kernels::Fused),
            ),
            Case::new(
                Kernels::Decomposed.as_str(),
                fx.clean_forward_with(Kernels::Decomposed),
            ),
        ],
        rounds,
        iters,
    ));
    (kernel_step, kernel_forward)
}

/// The Stage II step against a clean forward: the group's medians (Stage II step, clean
/// forward) and the median of the relevance estimate within the measured steps.
fn stage2_group(
    name: &str,
    fx: &Fixture,
    rounds: usize,
    iters: usize,
) -> Result<(Vec<f64>, f64), BenchError> {
    let mut parts: Vec<(f64, f64)> = Vec::new();
    let mut stage2 = fx.stage2_step()?;
    let s2 = medians(&alternate(
        &format!("{name}: Stage II step vs clean forward"),
        vec![
            Case::new("Stage II step", || parts.push(stage2())),
            Case::new("clean forward", fx.clean_forward()),
        ],
        rounds,
        iters,
    ));
    // The first entry is the warm-up.
    let measured = &parts[1.min(parts.len())..];
    let relevance = median(&measured.iter().map(|p| p.0).collect::<Vec<_>>());
    Ok((s2, relevance))
}

/// The relevance estimate alone at [`FIXED_K`] and [`FIXED_DRAWS`], with the clean views
/// encoded and with their tokens cached, against a clean forward: the group's three medians.
fn relevance_fixed_group(
    name: &str,
    fx: &Fixture,
    rounds: usize,
    iters: usize,
) -> Result<Vec<f64>, BenchError> {
    Ok(medians(&alternate(
        &format!("{name}: relevance estimate at K = {FIXED_K}, M = {FIXED_DRAWS} vs clean forward"),
        vec![
            Case::new(
                "relevance estimate, clean views encoded",
                fx.relevance_estimate(FIXED_K, FIXED_DRAWS, false)?,
            ),
            Case::new(
                "relevance estimate, clean tokens cached",
                fx.relevance_estimate(FIXED_K, FIXED_DRAWS, true)?,
            ),
            Case::new("clean forward", fx.clean_forward()),
        ],
        rounds,
        iters,
    )))
}

/// Three-view frames per second of the simulator, on one thread and on the whole pool.
fn sim_frames(cfg: &SimConfig, rounds: usize, iters: usize) -> (f64, f64) {
    let eps = aligned_episodes(cfg, SIM_EPISODES);
    let m = medians(&alternate(
        &format!(
            "simulator: {SIM_EPISODES} three-view frames of {} px",
            cfg.image_side
        ),
        vec![
            Case::new("one thread", || {
                let _ = eps.iter().map(|e| e.frame().rgb.len()).sum::<usize>();
            }),
            Case::new("all threads", || {
                let _ = eps.par_iter().map(|e| e.frame().rgb.len()).sum::<usize>();
            }),
        ],
        rounds,
        iters,
    ));
    let n = SIM_EPISODES as f64;
    (n / m[0], n / m[1])
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

fn cell(v: f64, unit: &str) -> String {
    if v.is_finite() {
        format!("{v:.2}{unit}")
    } else {
        "-".into()
    }
}

/// Prints the table: the machine, the backend and each size's twin, then one row per measure
/// ([`rows`]) with a column per size, and the simulator's frame rates.
fn print_table(results: &[SizeResult], sim: (f64, f64), machine: &str, selected: &Backend) {
    tracing::info!("");
    tracing::info!("cargo xtask bench | {machine}");
    tracing::info!("{}", selected.banner);
    print_twins(results);
    let mut header = format!("{:<50}", "measure");
    for r in results {
        header += &format!(" {:>16}", format!("{} (b{})", r.size.name(), r.batch));
    }
    tracing::info!("");
    tracing::info!("{header}");
    for (label, f) in rows() {
        let mut line = format!("{label:<50}");
        for r in results {
            line += &format!(" {:>16}", f(r));
        }
        tracing::info!("{line}");
    }
    tracing::info!(
        "{:<50} {:>16}",
        "simulator three-view frames/s, one thread",
        cell(sim.0, "")
    );
    tracing::info!(
        "{:<50} {:>16}",
        format!(
            "simulator three-view frames/s, {} threads",
            selected.threads
        ),
        cell(sim.1, "")
    );
}

/// How the PyTorch twin fared at each size, one line each.
fn print_twins(results: &[SizeResult]) {
    for r in results {
        let twin = match &r.twin {
            TwinOutcome::Off => "off (--no-twin)".to_string(),
            TwinOutcome::Failed(why) => format!("skipped: {why}"),
            TwinOutcome::Ran(info) => format!(
                "torch {} on {}, {} threads, OMP_WAIT_POLICY={}",
                info.get("torch").and_then(Value::as_str).unwrap_or("?"),
                info.get("device").and_then(Value::as_str).unwrap_or("?"),
                info.get("threads").and_then(Value::as_u64).unwrap_or(0),
                info.get("omp_wait_policy")
                    .and_then(Value::as_str)
                    .unwrap_or("unset")
            ),
        };
        tracing::info!("PyTorch twin at {}: {twin}", r.size.name());
    }
}

/// One measure of the table: its label, and its cell from a size's results.
type Row = (&'static str, fn(&SizeResult) -> String);

/// The table's measures, in order.
fn rows() -> Vec<Row> {
    vec![
        ("parameters, Rust / twin", |r| {
            let twin = r.twin_params.map_or("-".into(), |p| p.to_string());
            format!("{} / {twin}", r.params)
        }),
        ("training step, Rust (ms)", |r| cell(r.step * 1e3, "")),
        ("training step, PyTorch twin (ms)", |r| {
            cell(r.twin_step * 1e3, "")
        }),
        ("  ratio Rust / PyTorch", |r| {
            cell(r.step / r.twin_step, "x")
        }),
        ("training step, fused kernels (ms)", |r| {
            cell(r.step_fused * 1e3, "")
        }),
        ("training step, decomposed kernels (ms)", |r| {
            cell(r.step_decomposed * 1e3, "")
        }),
        ("  ratio fused / decomposed", |r| {
            cell(r.step_fused / r.step_decomposed, "x")
        }),
        ("clean forward, fused / decomposed kernels", |r| {
            cell(r.forward_fused / r.forward_decomposed, "x")
        }),
        ("training step, ViT frozen, cached tokens (ms)", |r| {
            cell(r.frozen_cached * 1e3, "")
        }),
        ("training step, ViT frozen, images (ms)", |r| {
            cell(r.frozen_images * 1e3, "")
        }),
        ("  ratio cached tokens / images", |r| {
            cell(r.frozen_cached / r.frozen_images, "x")
        }),
        ("training step, achieved GFLOP/s", |r| cell(r.gflops(), "")),
        ("matmul 1024^3 f32, GFLOP/s", |r| {
            cell(r.matmul_gflops(), "")
        }),
        ("  training step / matmul", |r| {
            cell(100.0 * r.gflops() / r.matmul_gflops(), "%")
        }),
        ("Stage II step (ms)", |r| cell(r.stage2 * 1e3, "")),
        ("  relevance estimate (ms)", |r| cell(r.relevance * 1e3, "")),
        ("clean forward (ms)", |r| cell(r.clean_forward * 1e3, "")),
        ("  ratio Stage II step / clean forward", |r| {
            cell(r.stage2 / r.clean_forward, "x")
        }),
        ("  ratio relevance estimate / clean forward", |r| {
            cell(r.relevance / r.clean_forward, "x")
        }),
        ("relevance estimate at K = 2, M = 1 / clean forward", |r| {
            cell(r.relevance_fixed / r.clean_forward_fixed, "x")
        }),
        ("  the same, clean tokens from the cache", |r| {
            cell(r.relevance_fixed_cached / r.clean_forward_fixed, "x")
        }),
        ("Stage III step, PCGrad (ms)", |r| {
            cell(r.stage3_pcgrad * 1e3, "")
        }),
        ("Stage III step, plain sum (ms)", |r| {
            cell(r.stage3_plain * 1e3, "")
        }),
        ("  ratio PCGrad / plain sum", |r| {
            cell(r.stage3_pcgrad / r.stage3_plain, "x")
        }),
        ("inference chunk b1, cached prefix (ms)", |r| {
            cell(r.inference_cached * 1e3, "")
        }),
        ("inference chunk b1, recomputed prefix (ms)", |r| {
            cell(r.inference_uncached * 1e3, "")
        }),
        ("  ratio recomputed / cached", |r| {
            cell(r.inference_uncached / r.inference_cached, "x")
        }),
    ]
}

/// Runs the benchmark (see the module docs).
///
/// # Errors
/// [`BenchError`]: options that ask for nothing, config, data or network errors, and a
/// `bench.json` that cannot be written; a twin that cannot run is reported in the results
/// instead.
pub fn run(opts: &Options, selected: &Backend, root: &Path) -> Result<(), BenchError> {
    if opts.rounds == 0 || opts.iters == 0 {
        return Err(BenchError::Options(
            "--rounds and --iters must be at least 1",
        ));
    }
    if opts.sizes.is_empty() {
        return Err(BenchError::Options("--sizes names no size (quick, probe)"));
    }
    let started = Instant::now();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let machine = format!("{}, {cores} logical cores", cpu_model());
    let mut results = Vec::new();
    for &size in &opts.sizes {
        results.push(bench_size(size, root, opts, selected)?);
    }
    let sim_cfg = ExperimentConfig::load(&root.join(opts.sizes[0].config()))?.sim;
    let sim = sim_frames(&sim_cfg, opts.rounds, opts.iters);
    print_table(&results, sim, &machine, selected);

    let sizes: serde_json::Map<String, Value> = results
        .iter()
        .map(|r| (r.size.name().to_string(), r.json()))
        .collect();
    let report = json!({
        "bench": "cargo xtask bench",
        "machine": {
            "cpu": cpu_model(),
            "cores": cores,
            "backend": selected.name,
            "device": selected.description,
            "threads": selected.threads,
        },
        "rounds": opts.rounds,
        "iters_per_round": opts.iters,
        "sizes": sizes,
        "simulator": {
            "image_side": sim_cfg.image_side,
            "frames_per_s_one_thread": sim.0,
            "frames_per_s_all_threads": sim.1,
        },
        "wall_s": started.elapsed().as_secs_f64(),
    });
    actgaze_core::run::write_json(&opts.out, &report)?;
    tracing::info!(
        "wrote {} ({:.0} s in all)",
        opts.out.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
