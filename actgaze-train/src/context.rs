//! Everything a stage needs: the config, the run directory, the device, the demonstrations, the
//! metric log, and how to report progress.

use std::path::Path;

use actgaze_core::run::{RunLayout, RunMetadata, write_json};
use actgaze_core::{ExperimentConfig, TaskName};
use actgaze_policy::{PolicyNet, PolicyNetConfig, load_checkpoint};
use burn::tensor::Device;
use indicatif::{ProgressBar, ProgressStyle};

use crate::data::{DemoData, dataset_dir, ensure_dataset, read_lerobot};
use crate::error::{Result, TrainError};
use crate::metrics::MetricsLog;

/// Number of camera views of the benchmark.
pub const VIEWS: usize = actgaze_sim::CAMERA_NAMES.len();

/// What the command line knows about the process that the run records.
#[derive(Debug, Clone)]
pub struct RunInfo {
    /// `git rev-parse HEAD`, or `unknown`.
    pub git_commit: String,
    /// Backend name.
    pub backend: String,
    /// Device description.
    pub device: String,
    /// Compute threads.
    pub threads: usize,
}

/// Where a run's demonstrations come from.
#[derive(Debug, Clone, PartialEq)]
pub enum DataSource {
    /// The simulator's expert demonstrations, generated and cached under `data.dir`.
    Simulator,
    /// A LeRobot v3.0 dataset on disk (`data.source`).
    LeRobot {
        /// The dataset directory.
        dir: std::path::PathBuf,
        /// Whether its frames carry ground-truth relevance boxes (S_GT can be computed).
        has_gt_boxes: bool,
        /// Whether actgaze wrote it from the simulator (so closed-loop evaluation applies).
        from_simulator: bool,
    },
}

impl DataSource {
    /// Whether the simulator can evaluate policies trained on this data in closed loop: its
    /// own demonstrations, or a LeRobot dataset that actgaze exported from them.
    pub fn simulated(&self) -> bool {
        match self {
            DataSource::Simulator => true,
            DataSource::LeRobot { from_simulator, .. } => *from_simulator,
        }
    }
}

/// The shared state of a training run.
pub struct TrainContext {
    /// The resolved config.
    pub cfg: ExperimentConfig,
    /// The task.
    pub task: TaskName,
    /// The run directory.
    pub run: RunLayout,
    /// Inference device; `.autodiff()` gives the training device.
    pub device: Device,
    /// The demonstrations.
    pub data: DemoData,
    /// Where they came from.
    pub source: DataSource,
    /// `metrics.jsonl`.
    pub metrics: MetricsLog,
    /// Whether stages continue from their resume slots.
    pub resume: bool,
    /// Draw progress bars (on a terminal) and print stage lines.
    pub verbose: bool,
    /// Stop with [`TrainError::Interrupted`] right after the resume checkpoint of this step, as
    /// if the process had been killed there (for tests of `--resume`).
    pub interrupt_after: Option<usize>,
    /// The frozen ViT's tokens per frame, shared by the stages that read them
    /// ([`crate::token_cache::TokenCache::shared`]); `None` until a stage makes it.
    pub vision_tokens: Option<crate::token_cache::SharedTokenCache>,
}

impl TrainContext {
    /// Prepares the run directory `out` (creating it, writing the resolved config and metadata)
    /// and loads or generates the demonstrations.
    ///
    /// An existing run directory is reused: its `config.toml` must equal the resolved config
    /// (otherwise the run would mix settings), so a different config needs a new `--out`.
    ///
    /// # Errors
    /// [`TrainError::RunDir`] for a directory whose config differs; data and I/O errors.
    pub fn prepare(
        cfg: ExperimentConfig,
        out: &Path,
        device: Device,
        info: &RunInfo,
        resume: bool,
        verbose: bool,
    ) -> Result<Self> {
        cfg.validate()?;
        // A LeRobot dataset is read before the run directory is touched, so a dataset that
        // fails to read leaves no run behind.
        let lerobot = match &cfg.data.source {
            None => None,
            Some(dir) => Some(lerobot_source(&cfg, dir, verbose)?),
        };
        let run = claim_run_dir(&cfg, out, info)?;
        let task = cfg.task;
        let (dataset, source) = match lerobot {
            None => {
                let dir = dataset_dir(&cfg, task);
                if verbose {
                    tracing::info!("data: {}", dir.display());
                }
                (ensure_dataset(&cfg, task, &dir)?, DataSource::Simulator)
            }
            Some(found) => found,
        };
        let data = DemoData::new(dataset, &cfg);
        if verbose && data.recorded_actions && data.action_space.is_target() {
            let space = format!("{:?}", cfg.policy.action_space).to_lowercase();
            tracing::info!(
                "data: the actions are used as recorded: policy.action_space = \"{}\" turns the \
                 simulator's 5-wide pose deltas into targets, and this dataset's state and \
                 action are {} and {} wide",
                space,
                data.dataset.state_dim(),
                data.dataset.action_dim()
            );
        }
        let metrics = MetricsLog::open(&run.metrics())?;
        Ok(TrainContext {
            cfg,
            task,
            run,
            device,
            data,
            source,
            metrics,
            resume,
            verbose,
            interrupt_after: None,
            vision_tokens: None,
        })
    }

    /// The policy network configuration of this run, at the dataset's state and action widths
    /// (the simulator's 5 and 5, or a LeRobot dataset's own). A dataset whose actions are used as
    /// recorded ([`DemoData::recorded_actions`]) records `policy.action_space = "delta"` in the
    /// checkpoint, so that executing the policy returns the actions as they were recorded
    /// rather than subtracting the state from them as a target-pose policy would.
    pub fn policy_config(&self) -> PolicyNetConfig {
        let mut config = PolicyNetConfig::from_experiment(
            &self.cfg,
            VIEWS,
            self.data.dataset.state_dim(),
            self.data.dataset.action_dim(),
            self.data.tokenizer.vocab_size(),
        );
        if self.data.recorded_actions {
            config.policy.action_space = actgaze_core::config::ActionSpace::Delta;
        }
        config
    }

    /// Loads the saved stage output `name` (e.g. `stage1`) onto `device`, on the config's
    /// kernels.
    ///
    /// # Errors
    /// Checkpoint errors naming the file.
    pub fn load_policy(&self, name: &str, device: &Device) -> Result<PolicyNet> {
        let (net, _) = load_checkpoint(
            &self.run.checkpoint(name),
            &self.run.checkpoint_meta(name),
            device,
        )?;
        Ok(net.with_kernels(self.cfg.kernels))
    }

    /// Drops `stage`'s metric records after `step` (lines an interrupted run wrote past its last
    /// checkpoint) and reopens the log.
    ///
    /// # Errors
    /// I/O errors naming the file.
    pub fn truncate_metrics(&mut self, stage: &str, step: usize) -> Result<()> {
        MetricsLog::truncate_stage_after(&self.run.metrics(), stage, step)?;
        self.metrics = MetricsLog::open(&self.run.metrics())?;
        Ok(())
    }

    /// Logs a line (when verbose), as a `tracing` info event: the binary's subscriber decides
    /// where it goes.
    pub fn say(&self, line: impl AsRef<str>) {
        if self.verbose {
            tracing::info!("{}", line.as_ref());
        }
    }

    /// Logs a line (when verbose) with the progress bar hidden while the subscriber writes it,
    /// so the line lands above the bar and the bar is redrawn under it.
    pub fn line(&self, bar: &ProgressBar, line: impl AsRef<str>) {
        if self.verbose {
            bar.suspend(|| tracing::info!("{}", line.as_ref()));
        }
    }

    /// A progress bar over `len` steps at `pos`, showing the message and steps per second;
    /// hidden when not verbose or not on a terminal.
    pub fn progress(&self, stage: &str, len: u64, pos: u64) -> ProgressBar {
        let bar = if self.verbose {
            ProgressBar::new(len)
        } else {
            ProgressBar::hidden()
        };
        bar.set_style(
            ProgressStyle::with_template(
                "{prefix:>7} [{bar:30}] {pos}/{len} {msg} ({per_sec}, eta {eta})",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        bar.set_prefix(stage.to_string());
        bar.set_position(pos);
        bar
    }
}

/// Reads the LeRobot dataset `dir` of a run's `data.source`, with the source it records.
///
/// # Errors
/// Read errors naming the file; [`actgaze_core::CoreError::Config`] for pretraining on a dataset
/// the simulator did not export.
fn lerobot_source(
    cfg: &ExperimentConfig,
    dir: &Path,
    verbose: bool,
) -> Result<(actgaze_sim::Dataset, DataSource)> {
    let started = std::time::Instant::now();
    let read = read_lerobot(cfg, dir)?;
    if verbose {
        tracing::info!(
            "data: LeRobot dataset {} ({} episodes, {} frames, {} fps, state {} and \
                 action {} wide, ground-truth boxes: {}; read in {:.1} s)",
            dir.display(),
            read.dataset.episodes.len(),
            read.dataset.frames(),
            read.fps,
            read.dataset.state_dim(),
            read.dataset.action_dim(),
            if read.has_gt_boxes { "yes" } else { "no" },
            started.elapsed().as_secs_f64()
        );
    }
    if !read.from_simulator && cfg.pretrain.optim.steps > 0 {
        // Pretraining regresses the simulator's object poses, replayed from the
        // demonstrations; a foreign dataset has neither.
        return Err(actgaze_core::CoreError::config(
            "pretrain.optim.steps",
            format!(
                "is {}, but perception pretraining regresses the simulator's object \
                     poses and {} was not exported from the simulator; set it to 0 (and \
                     stage1.freeze_vision = false, so Stage I trains the encoder), as \
                     configs/smoke.toml does",
                cfg.pretrain.optim.steps,
                dir.display()
            ),
        )
        .into());
    }
    let source = DataSource::LeRobot {
        dir: dir.to_path_buf(),
        has_gt_boxes: read.has_gt_boxes,
        from_simulator: read.from_simulator,
    };
    Ok((read.dataset, source))
}

/// The run directory `out` for `cfg`: its `config.toml` written, or checked equal to `cfg` when
/// it is already there, and its `metadata.json` written.
///
/// # Errors
/// [`TrainError::RunDir`] for a directory whose config differs; I/O errors naming the file.
fn claim_run_dir(cfg: &ExperimentConfig, out: &Path, info: &RunInfo) -> Result<RunLayout> {
    let run = RunLayout::new(out);
    let resolved = cfg.to_toml_string();
    if run.config().is_file() {
        // Compared as settings, not text: a field added later with its default is the same
        // config.
        let existing = ExperimentConfig::load(&run.config())?;
        if existing != *cfg {
            return Err(TrainError::RunDir {
                path: out.to_path_buf(),
                reason: "holds a run with a different config.toml; choose another --out (or \
                         delete the directory) to train with these settings"
                    .into(),
            });
        }
    } else {
        actgaze_core::run::atomic_write(&run.config(), resolved.as_bytes())?;
    }
    let meta = RunMetadata {
        schema: RunMetadata::SCHEMA,
        actgaze_version: env!("CARGO_PKG_VERSION").into(),
        git_commit: info.git_commit.clone(),
        backend: info.backend.clone(),
        device: info.device.clone(),
        threads: info.threads,
        seed: cfg.seed,
        created_unix: std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0),
    };
    write_json(&run.metadata(), &meta)?;
    Ok(run)
}
