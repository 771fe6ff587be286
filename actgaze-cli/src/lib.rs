//! The actgaze command line, for users: `train | eval | reproduce | render | demos | dataset |
//! bench | explain`, as the installed `actgaze` binary (`cargo install --path actgaze-cli`)
//! and, with the repository chores added, as `cargo xtask` inside a clone. Both parse
//! [`Command`] and call [`run`], so the two cannot drift.
//!
//! A thin layer: it parses arguments into one validated `ExperimentConfig`, picks the backend
//! and device, schedules `reproduce`'s child processes, and calls the library crates for the
//! rest (`actgaze-pipeline` for the jobs, `actgaze-sim` for renders, `actgaze-bench`).
//! Nothing but the two binaries imports this crate; it and they are the only places that use
//! `anyhow`.

pub mod backend;
pub mod explain;
pub mod logging;
pub mod reproduce;

pub use logging::init_logging;

use std::path::{Path, PathBuf};

use actgaze_core::config::{Kernels, Method};
use actgaze_core::{Condition, ExperimentConfig, TaskName};
use actgaze_pipeline::demos::{apply_cameras, demos, demos_lerobot, describe_dataset};
use actgaze_pipeline::main_job::{self, Start, Step};
use anyhow::{Context, bail};
use clap::{Args, Subcommand};

use backend::BackendChoice;

/// A command of the command line (`actgaze COMMAND`, `cargo xtask COMMAND`).
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the pipeline: demonstrations, Stage I, Stage II, base continuation, Stage III, eval.
    Train(TrainArgs),
    /// Re-evaluate a finished run (closed-loop success and S_GT) into a new report.
    Eval(EvalArgs),
    /// Run the paper's experiments on the simulator into one combined report.
    Reproduce(ReproduceArgs),
    /// Write PNGs of the three camera views, with ground-truth boxes, and a contact sheet.
    Render(RenderArgs),
    /// Generate an expert demonstration dataset.
    Demos(DemosArgs),
    /// Read a LeRobot v3.0 dataset as training would and print what it holds and how fast.
    Dataset(DatasetArgs),
    /// Run the speed benchmarks and write bench.json.
    Bench(BenchArgs),
    /// Explain a LeRobot ACT policy on dataset frames: counterfactual relevance and attention.
    Explain(explain::ExplainArgs),
}

/// Backend and thread options shared by the commands that compute.
#[derive(Debug, Args)]
pub struct BackendArgs {
    /// Compute backend: `auto` takes wgpu when compiled in and an adapter exists.
    #[arg(long, value_enum, default_value = "auto")]
    backend: BackendChoice,
    /// CPU worker threads (0 = one per core, or RAYON_NUM_THREADS).
    #[arg(long, default_value_t = 0)]
    threads: usize,
}

/// Options of `train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Experiment config (TOML).
    #[arg(long, default_value = "configs/quick.toml")]
    config: PathBuf,
    /// Run directory (default: `runs/<preset>-<task>`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Task, overriding the config's `task`.
    #[arg(long)]
    task: Option<TaskName>,
    /// Stages to run, e.g. `1`, `1,2`, `2,3`, `all`; the others are read from the run directory.
    #[arg(long, default_value = "all")]
    stages: String,
    /// Continue an interrupted run from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Remove the run already in `--out` first (with `--stages` that leave out Stage I, only
    /// the outputs of the stages asked for and of the later ones trained from them) and train
    /// again.
    #[arg(long, conflicts_with = "resume")]
    overwrite: bool,
    /// CPU kernels (`fused` or `decomposed`), overriding the config's `kernels`.
    #[arg(long)]
    kernels: Option<Kernels>,
    /// Training method after Stage I (`actgaze`, `cot_grounding`, `implicit_grounding`),
    /// overriding the config's `method`.
    #[arg(long)]
    method: Option<Method>,
    /// A LeRobot v3.0 dataset to train on instead of the simulator's demonstrations (sets
    /// `data.source`).
    #[arg(long)]
    dataset: Option<PathBuf>,
    /// The dataset's camera feature (video or image) for a view, `VIEW=KEY` (views `head`,
    /// `wrist_left`, `wrist_right`), e.g. `head=observation.images.cam_high`; repeatable (sets
    /// `[data.lerobot]`).
    #[arg(long = "camera", value_name = "VIEW=KEY")]
    cameras: Vec<String>,
    #[command(flatten)]
    backend: BackendArgs,
}

/// Options of `eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// The run directory to evaluate.
    #[arg(long)]
    run: PathBuf,
    /// Visual condition.
    #[arg(long, default_value = "clean")]
    condition: Condition,
    /// Number of episodes from the config's first evaluation seed.
    #[arg(long, conflicts_with = "seeds")]
    episodes: Option<usize>,
    /// Seed range `A..B` (B exclusive).
    #[arg(long)]
    seeds: Option<String>,
    /// Actions of each chunk executed before replanning, instead of the checkpoints'
    /// `policy.execute_steps` (1 to `policy.chunk`; recorded in the report).
    #[arg(long)]
    execute_steps: Option<usize>,
    /// Also evaluate a freshly initialized (untrained) policy on the same seeds.
    #[arg(long)]
    untrained: bool,
    #[command(flatten)]
    backend: BackendArgs,
}

/// Options of `reproduce`.
#[derive(Debug, Args)]
pub struct ReproduceArgs {
    /// `quick` or `paper` (the config `configs/<preset>.toml`).
    #[arg(long, default_value = "quick")]
    preset: String,
    /// A config file instead of the preset's.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output directory (default: `runs/reproduce-<preset>`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Experiments at once, each one process with one thread (default: `reproduce.jobs`).
    #[arg(long)]
    jobs: Option<usize>,
    /// Start at most N experiments, then stop; the same command later resumes.
    #[arg(long)]
    stop_after: Option<usize>,
    /// Only rebuild reproduce.md / reproduce.json from the finished experiments.
    #[arg(long)]
    report_only: bool,
    /// Run one experiment in this process (what the scheduler's children run).
    #[arg(long, hide = true)]
    only: Option<String>,
    #[command(flatten)]
    backend: BackendArgs,
}

/// Options of `render`.
#[derive(Debug, Args)]
pub struct RenderArgs {
    /// Task.
    #[arg(long)]
    task: TaskName,
    /// Visual condition.
    #[arg(long, default_value = "clean")]
    condition: Condition,
    /// Episode seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output directory.
    #[arg(long)]
    out: PathBuf,
    /// Experiment config whose `[sim]` section is used.
    #[arg(long, default_value = "configs/quick.toml")]
    config: PathBuf,
}

/// The on-disk format of `demos`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DemosFormat {
    /// actgaze's own: a JSON manifest and checksummed safetensors shards.
    Safetensors,
    /// LeRobot v3.0: parquet, AV1 video per camera, metadata.
    Lerobot,
}

/// Options of `demos`.
#[derive(Debug, Args)]
pub struct DemosArgs {
    /// Task.
    #[arg(long)]
    task: TaskName,
    /// Output format.
    #[arg(long, value_enum, default_value = "safetensors")]
    format: DemosFormat,
    /// LeRobot cameras as image features (PNG bytes in the data files, LeRobot's
    /// `use_videos=False`) instead of AV1 videos; needs no FFmpeg.
    #[arg(long)]
    image_features: bool,
    /// AV1 constant rate factor of the LeRobot videos (lower keeps more detail).
    #[arg(long, default_value_t = actgaze_lerobot::VideoConfig::default().crf)]
    crf: u32,
    /// Split the LeRobot dataset: at most N episodes a data file, a video file per camera and
    /// an episodes file (`data/chunk-000/file-000.parquet`, `file-001`, ...); one file of each
    /// kind when not given.
    #[arg(long, value_name = "N")]
    episodes_per_file: Option<std::num::NonZeroUsize>,
    /// Number of expert episodes.
    #[arg(long)]
    episodes: usize,
    /// Output dataset directory.
    #[arg(long)]
    out: PathBuf,
    /// First episode seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Experiment config whose `[sim]` and `[data]` sections are used.
    #[arg(long, default_value = "configs/quick.toml")]
    config: PathBuf,
}

/// Options of `dataset`.
#[derive(Debug, Args)]
pub struct DatasetArgs {
    /// The LeRobot v3.0 dataset directory.
    #[arg(long)]
    dataset: PathBuf,
    /// The dataset's camera feature (video or image) for a view, `VIEW=KEY`; repeatable.
    #[arg(long = "camera", value_name = "VIEW=KEY")]
    cameras: Vec<String>,
    /// Experiment config whose `[sim]`, `[data]` and `task` are used.
    #[arg(long, default_value = "configs/quick.toml")]
    config: PathBuf,
    /// The same demonstrations in actgaze's safetensors format, read and timed beside it.
    #[arg(long)]
    shards: Option<PathBuf>,
}

/// Options of `bench`.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Where to write the results.
    #[arg(long, default_value = "bench.json")]
    out: PathBuf,
    /// Rounds of every comparison (the cases alternate, the first one rotating).
    #[arg(long, default_value_t = 5)]
    rounds: usize,
    /// Iterations of every case per round.
    #[arg(long, default_value_t = 2)]
    iters: usize,
    /// Model sizes: `quick` (configs/quick.toml), `probe` (configs/bench-probe.toml) and `paper`
    /// (configs/paper.toml, for a GPU).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "quick,probe")]
    sizes: Vec<BenchSize>,
    /// Skip the PyTorch twin (bench/twin.py; it installs torch into bench/.venv on first use).
    #[arg(long)]
    no_twin: bool,
    #[command(flatten)]
    backend: BackendArgs,
}

/// A model size of `bench` ([`actgaze_bench::suite::Size`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchSize {
    /// The quick preset (`configs/quick.toml`).
    Quick,
    /// The small probe model (`configs/bench-probe.toml`).
    Probe,
    /// The paper's settings (`configs/paper.toml`; for a GPU).
    Paper,
}

impl From<BenchSize> for actgaze_bench::suite::Size {
    fn from(size: BenchSize) -> Self {
        match size {
            BenchSize::Quick => Self::Quick,
            BenchSize::Probe => Self::Probe,
            BenchSize::Paper => Self::Paper,
        }
    }
}

/// The presets built into this binary, so that an installed `actgaze` runs its defaults outside
/// a clone: a `--config configs/<preset>.toml` that is not on disk reads the built-in copy.
const PRESETS: [(&str, &str); 3] = [
    (
        "configs/quick.toml",
        include_str!("../../configs/quick.toml"),
    ),
    (
        "configs/paper.toml",
        include_str!("../../configs/paper.toml"),
    ),
    (
        "configs/smoke.toml",
        include_str!("../../configs/smoke.toml"),
    ),
];

/// The directory holding `bench/twin.py` (the PyTorch twin of `bench`): the current directory
/// when it is a clone, else the source tree this binary was built from.
fn workspace_root() -> PathBuf {
    let here = PathBuf::from(".");
    if here.join("bench").join("twin.py").is_file() {
        return here;
    }
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(Path::to_path_buf)
        .unwrap_or_default()
}

/// Reads, parses and validates the config at `path`; a preset's path (`configs/quick.toml`,
/// `paper`, `smoke`) that is not on disk reads the copy built into this binary, with a notice.
pub(crate) fn load_config(path: &Path) -> anyhow::Result<ExperimentConfig> {
    let built_in = PRESETS.iter().find(|(p, _)| Path::new(p) == path);
    if let Some((_, text)) = built_in.filter(|_| !path.exists()) {
        eprintln!(
            "notice: {} is not in this directory; using the copy built into this binary",
            path.display()
        );
        let cfg = ExperimentConfig::from_toml_str(text, path)?;
        cfg.validate()?;
        return Ok(cfg);
    }
    Ok(ExperimentConfig::load(path)?)
}

/// Parses `A..B` into the seeds `A, A+1, ..., B-1`.
fn parse_seed_range(text: &str) -> anyhow::Result<std::ops::Range<u64>> {
    let (a, b) = text
        .split_once("..")
        .with_context(|| format!("--seeds `{text}`: expected A..B"))?;
    let a: u64 = a
        .trim()
        .parse()
        .with_context(|| format!("--seeds `{text}`: bad start"))?;
    let b: u64 = b
        .trim()
        .parse()
        .with_context(|| format!("--seeds `{text}`: bad end"))?;
    if b <= a {
        bail!("--seeds `{text}`: the range is empty (B must be greater than A)");
    }
    Ok(a..b)
}

/// Runs one command of the command line.
///
/// # Errors
/// Whatever the job reports (a bad config, a refused run directory, an I/O error naming its
/// file, a non-finite loss, ...), with its causes.
pub fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Train(args) => args.run(),
        Command::Eval(args) => args.run(),
        Command::Reproduce(args) => args.run(),
        Command::Render(args) => args.run(),
        Command::Demos(args) => args.run(),
        Command::Dataset(args) => args.run(),
        Command::Bench(args) => args.run(),
        Command::Explain(args) => args.run(),
    }
}

impl TrainArgs {
    /// The config of `--config` with the command line's overrides (`--task`, `--kernels`,
    /// `--method`, `--camera`, `--dataset`), validated.
    fn config(&self) -> anyhow::Result<ExperimentConfig> {
        let mut cfg = load_config(&self.config)?;
        if let Some(task) = self.task {
            cfg.task = task;
        }
        if let Some(kernels) = self.kernels {
            cfg.kernels = kernels;
        }
        if let Some(method) = self.method {
            cfg.method = method;
        }
        apply_cameras(&mut cfg, &self.cameras)?;
        if let Some(dir) = &self.dataset {
            cfg.data.source = Some(dir.clone());
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// `train`: the pipeline's stages ([`TrainArgs::config`]'s experiment) on the selected
    /// backend.
    fn run(self) -> anyhow::Result<()> {
        let cfg = self.config()?;
        let stages = Step::parse_list(&self.stages)?;
        backend::init_threads(self.backend.threads)?;
        let selected = backend::select(self.backend.backend)?;
        println!("{}", selected.banner());
        let out = self.out.unwrap_or_else(|| main_job::default_run_dir(&cfg));
        let start = match (self.resume, self.overwrite) {
            (true, _) => Start::Resume,
            (false, true) => Start::Overwrite,
            (false, false) => Start::New,
        };
        Ok(main_job::train(cfg, &out, &stages, start, &selected)?)
    }
}

impl EvalArgs {
    /// `eval`: re-evaluates the run on the selected backend.
    fn run(self) -> anyhow::Result<()> {
        backend::init_threads(self.backend.threads)?;
        let selected = backend::select(self.backend.backend)?;
        println!("{}", selected.banner());
        let seeds = match &self.seeds {
            Some(text) => Some(parse_seed_range(text)?),
            None => None,
        };
        Ok(main_job::evaluate(
            &self.run,
            self.condition,
            self.episodes,
            seeds,
            self.execute_steps,
            self.untrained,
            &selected,
        )?)
    }
}

impl ReproduceArgs {
    /// `reproduce`: the preset's (or `--config`'s) experiments, scheduled by [`reproduce::run`].
    fn run(self) -> anyhow::Result<()> {
        if !matches!(self.preset.as_str(), "quick" | "paper" | "smoke") && self.config.is_none() {
            bail!(
                "--preset {}: unknown preset (quick, paper, smoke, or give --config)",
                self.preset
            );
        }
        let config = self
            .config
            .unwrap_or_else(|| PathBuf::from(format!("configs/{}.toml", self.preset)));
        let out = self
            .out
            .unwrap_or_else(|| PathBuf::from(format!("runs/reproduce-{}", self.preset)));
        backend::init_threads(self.backend.threads)?;
        let selected = backend::select(self.backend.backend)?;
        if self.only.is_none() {
            println!("{}", selected.banner());
        }
        let opts = reproduce::Options {
            config,
            out,
            jobs: self.jobs,
            only: self.only,
            stop_after: self.stop_after,
            report_only: self.report_only,
            backend_arg: format!("{:?}", self.backend.backend).to_lowercase(),
        };
        reproduce::run(&opts, &selected)
    }
}

impl RenderArgs {
    /// `render`: writes the episode's views and their contact sheet, naming each file.
    fn run(self) -> anyhow::Result<()> {
        let cfg = load_config(&self.config)?;
        let files =
            actgaze_sim::write_render(self.task, self.condition, self.seed, &self.out, &cfg.sim)?;
        for f in &files {
            println!("wrote {}", f.display());
        }
        Ok(())
    }
}

impl DemosArgs {
    /// `demos`: the expert dataset in the asked format.
    fn run(self) -> anyhow::Result<()> {
        let cfg = load_config(&self.config)?;
        Ok(match self.format {
            DemosFormat::Safetensors => {
                if self.episodes_per_file.is_some() || self.image_features {
                    bail!(
                        "--episodes-per-file and --image-features are options of a LeRobot \
                         dataset: add --format lerobot"
                    );
                }
                demos(&cfg, self.task, self.episodes, self.seed, &self.out)
            }
            DemosFormat::Lerobot => {
                let per_file = self.episodes_per_file.map_or(usize::MAX, |n| n.get());
                let write_cfg = actgaze_lerobot::WriteConfig {
                    video: actgaze_lerobot::VideoConfig {
                        crf: self.crf,
                        ..Default::default()
                    },
                    episodes_per_data_file: per_file,
                    episodes_per_video_file: per_file,
                    episodes_per_meta_file: per_file,
                    image_features: self.image_features,
                    ..Default::default()
                };
                demos_lerobot(
                    &cfg,
                    self.task,
                    self.episodes,
                    self.seed,
                    &self.out,
                    &write_cfg,
                )
            }
        }?)
    }
}

impl DatasetArgs {
    /// `dataset`: reads the LeRobot dataset as training would and describes it.
    fn run(self) -> anyhow::Result<()> {
        let mut cfg = load_config(&self.config)?;
        apply_cameras(&mut cfg, &self.cameras)?;
        Ok(describe_dataset(
            &cfg,
            &self.dataset,
            self.shards.as_deref(),
        )?)
    }
}

impl BenchArgs {
    /// `bench`: the speed benchmarks on the selected backend ([`actgaze_bench::suite::run`]).
    fn run(self) -> anyhow::Result<()> {
        backend::init_threads(self.backend.threads)?;
        let selected = backend::select(self.backend.backend)?;
        println!("{}", selected.banner());
        let opts = actgaze_bench::suite::Options {
            out: self.out,
            rounds: self.rounds,
            iters: self.iters,
            sizes: self.sizes.into_iter().map(Into::into).collect(),
            twin: !self.no_twin,
        };
        let backend = actgaze_bench::suite::Backend {
            device: selected.device.clone(),
            name: selected.name,
            description: selected.description.clone(),
            threads: selected.threads,
            banner: selected.banner(),
        };
        Ok(actgaze_bench::suite::run(
            &opts,
            &backend,
            &workspace_root(),
        )?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_ranges_parse_and_reject_empty_ranges() {
        assert_eq!(parse_seed_range("1000..1010").expect("valid"), 1000..1010);
        assert!(parse_seed_range("5..5").is_err());
        assert!(parse_seed_range("a..5").is_err());
        assert!(parse_seed_range("5").is_err());
    }

    #[derive(Debug, clap::Parser)]
    struct Cli {
        #[command(subcommand)]
        command: Command,
    }

    #[test]
    fn the_built_in_presets_parse_and_validate() {
        for (path, text) in PRESETS {
            let cfg = ExperimentConfig::from_toml_str(text, Path::new(path)).expect(path);
            cfg.validate().expect(path);
        }
        let missing = Path::new("configs/no-such-preset.toml");
        assert!(load_config(missing).is_err());
    }

    #[test]
    fn the_cli_definition_is_consistent() {
        use clap::CommandFactory;
        Cli::command().debug_assert();
    }
}
