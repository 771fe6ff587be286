//! `reproduce` (`actgaze reproduce`, `cargo xtask reproduce`): the paper's experiments on the
//! simulator, in one resumable command that writes one combined report (`reproduce.md`,
//! `reproduce.json`). The experiments, their
//! directories and the tables are `actgaze_eval::reproduction`'s, one experiment's training and
//! evaluation is `actgaze_pipeline::experiment`'s; this module schedules them.
//!
//! Experiments run as child processes of this binary (`--only <id>`), `reproduce.jobs` at once,
//! each with one compute thread (burn-flex gains nothing from a second thread at these sizes,
//! so two experiments at once finish about twice as fast). Every number depends only on the
//! config and the seed, not on scheduling. Interrupt it at any time: the same command skips
//! the finished experiments and resumes the others from their last checkpoints. The binary is
//! copied into the output directory first, so rebuilding the workspace meanwhile cannot mix
//! versions.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use actgaze_core::run::atomic_write;
use actgaze_core::{ExperimentConfig, TaskName};
use actgaze_eval::reproduction::{Experiment, is_done, plan, write_combined};
use actgaze_pipeline::experiment::run_experiment;
use anyhow::{Context, bail};

use actgaze_pipeline::Compute;

/// Options of `reproduce`.
#[derive(Debug, Clone)]
pub struct Options {
    /// The preset's config file.
    pub config: PathBuf,
    /// The output directory.
    pub out: PathBuf,
    /// Experiments at once (overrides `reproduce.jobs`).
    pub jobs: Option<usize>,
    /// Run only this experiment, in this process (what the children run).
    pub only: Option<String>,
    /// Start at most this many experiments, then stop (resume later with the same command).
    pub stop_after: Option<usize>,
    /// Only rebuild the combined report from what is finished.
    pub report_only: bool,
    /// `--backend` as given, passed on to the children.
    pub backend_arg: String,
}

const SAVED_CONFIG: &str = "reproduce-config.toml";

/// `reproduce`.
///
/// # Errors
/// Config, training, evaluation and I/O errors; a failed experiment (named, with its log).
pub fn run(opts: &Options, backend: &Compute) -> anyhow::Result<()> {
    let saved = opts.out.join(SAVED_CONFIG);
    if let Some(id) = &opts.only {
        // A child of the scheduler, which holds the output directory.
        let cfg = ExperimentConfig::load(&saved)?;
        return Ok(run_experiment(&cfg, &opts.out, id, backend)?);
    }
    let _lock = actgaze_pipeline::own_dir(&opts.out)?;
    let cfg = {
        let cfg = crate::load_config(&opts.config)?;
        if saved.is_file() {
            // Compared as settings, not text: a field added later with its default is the same
            // config.
            let existing = ExperimentConfig::load(&saved)?;
            if existing != cfg {
                bail!(
                    "{} holds a reproduction with a different config ({}); choose another \
                     --out or delete it",
                    opts.out.display(),
                    saved.display()
                );
            }
        } else {
            std::fs::create_dir_all(&opts.out)
                .with_context(|| format!("creating {}", opts.out.display()))?;
            atomic_write(&saved, cfg.to_toml_string().as_bytes())?;
        }
        cfg
    };
    if !opts.report_only {
        schedule(&cfg, opts, backend)?;
    }
    let (md, json) = write_combined(&cfg, &opts.out)?;
    println!("\n{}", std::fs::read_to_string(&md)?);
    println!("wrote {} and {}", md.display(), json.display());
    Ok(())
}

/// A running child.
struct Running {
    id: String,
    child: Child,
    log: PathBuf,
    started: Instant,
}

/// Runs every experiment of the plan that is not done: the demonstrations first, then the
/// experiments as children, [`Options::jobs`] at a time, each once its dependencies are done;
/// stops launching at the first failure or after [`Options::stop_after`] launches.
fn schedule(cfg: &ExperimentConfig, opts: &Options, backend: &Compute) -> anyhow::Result<()> {
    let all = plan(cfg);
    let out = &opts.out;
    let jobs = opts.jobs.unwrap_or(cfg.reproduce.jobs).max(1);
    let logs = out.join("logs");
    std::fs::create_dir_all(&logs)?;
    std::fs::create_dir_all(out.join("done"))?;
    let bin = private_binary(out)?;
    demonstrations(cfg, &all)?;

    let mut s = Scheduler {
        cfg,
        opts,
        all,
        logs,
        bin,
        jobs,
        started: Instant::now(),
        running: Vec::new(),
        launched: 0,
        failed: Vec::new(),
    };
    println!(
        "reproduce: {} experiments ({} already done), {jobs} at a time, backend {}, output {}",
        s.all.len(),
        s.done(),
        backend.name,
        out.display()
    );
    let mut last_status = Instant::now();
    loop {
        s.reap()?;
        s.launch_ready()?;
        if s.running.is_empty() {
            break;
        }
        if last_status.elapsed() >= Duration::from_secs(60) {
            last_status = Instant::now();
            s.print_status();
        }
        std::thread::sleep(Duration::from_millis(500));
    }
    s.finish()
}

/// Copies this binary into `out/.bin`, so a rebuild during the reproduction changes nothing,
/// and returns the copy's path.
fn private_binary(out: &Path) -> anyhow::Result<PathBuf> {
    let exe = std::env::current_exe().context("locating this binary")?;
    let bin = out
        .join(".bin")
        .join(exe.file_name().unwrap_or(std::ffi::OsStr::new("actgaze")));
    std::fs::create_dir_all(bin.parent().expect("has a parent"))?;
    let tmp = bin.with_extension("tmp");
    std::fs::copy(&exe, &tmp)
        .with_context(|| format!("copying {} to {}", exe.display(), tmp.display()))?;
    std::fs::rename(&tmp, &bin)?;
    Ok(bin)
}

/// The demonstrations of every task in `all`, one task at a time, before any child starts:
/// children of the same task must not race to generate the same dataset.
fn demonstrations(cfg: &ExperimentConfig, all: &[Experiment]) -> anyhow::Result<()> {
    let mut tasks: Vec<TaskName> = Vec::new();
    for e in all {
        let t = e.task(cfg);
        if !tasks.contains(&t) {
            tasks.push(t);
        }
    }
    for t in tasks {
        let c = task_config(cfg, t);
        let dir = actgaze_train::data::dataset_dir(&c, t);
        actgaze_train::data::ensure_dataset(&c, t, &dir)
            .with_context(|| format!("demonstrations of {t} in {}", dir.display()))?;
    }
    Ok(())
}

/// The scheduler's state while its children run.
struct Scheduler<'a> {
    cfg: &'a ExperimentConfig,
    opts: &'a Options,
    /// The plan.
    all: Vec<Experiment>,
    /// The children's logs (`<out>/logs/<id>.log`).
    logs: PathBuf,
    /// The private copy of this binary the children run.
    bin: PathBuf,
    /// Children at once.
    jobs: usize,
    started: Instant,
    running: Vec<Running>,
    /// Children started so far.
    launched: usize,
    /// The experiments whose child failed.
    failed: Vec<String>,
}

impl Scheduler<'_> {
    /// Experiments of the plan that are done.
    fn done(&self) -> usize {
        self.all
            .iter()
            .filter(|e| is_done(&self.opts.out, &e.id()))
            .count()
    }

    /// Reaps the children that have exited: a finished one rewrites the combined report, a
    /// failed one prints its log's last lines and is recorded.
    fn reap(&mut self) -> anyhow::Result<()> {
        let out = &self.opts.out;
        let total = self.all.len();
        let mut i = 0;
        while i < self.running.len() {
            if let Some(status) = self.running[i].child.try_wait()? {
                let r = self.running.remove(i);
                let ok = status.success() && is_done(out, &r.id);
                let done = self.done();
                println!(
                    "[{done}/{total} | {}] {} {} in {}",
                    clock(self.started.elapsed()),
                    r.id,
                    if ok { "finished" } else { "FAILED" },
                    clock(r.started.elapsed())
                );
                if !ok {
                    println!("  last lines of {}:", r.log.display());
                    for line in tail(&r.log, 8) {
                        println!("  | {line}");
                    }
                    self.failed.push(r.id);
                } else {
                    write_combined(self.cfg, out)?;
                }
            } else {
                i += 1;
            }
        }
        Ok(())
    }

    /// Starts the experiments that are ready (not done, not running, their dependencies done)
    /// while fewer than `jobs` run, none has failed and `--stop-after` allows.
    fn launch_ready(&mut self) -> anyhow::Result<()> {
        let out = &self.opts.out;
        let stop = self.opts.stop_after.is_some_and(|n| self.launched >= n);
        while self.failed.is_empty() && !stop && self.running.len() < self.jobs {
            let busy: Vec<&str> = self.running.iter().map(|r| r.id.as_str()).collect();
            let next = self.all.iter().find(|e| {
                let id = e.id();
                !is_done(out, &id)
                    && !busy.contains(&id.as_str())
                    && e.deps(self.cfg).iter().all(|d| is_done(out, d))
            });
            let Some(next) = next else { break };
            if self.opts.stop_after.is_some_and(|n| self.launched >= n) {
                break;
            }
            let running = self.spawn(next.id())?;
            self.running.push(running);
            self.launched += 1;
        }
        Ok(())
    }

    /// Starts the child of experiment `id`, its output appended to its log.
    fn spawn(&self, id: String) -> anyhow::Result<Running> {
        let out = &self.opts.out;
        let log = self.logs.join(format!("{id}.log"));
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)
            .with_context(|| format!("opening {}", log.display()))?;
        let child = Command::new(&self.bin)
            .args(["reproduce", "--out"])
            .arg(out)
            .args([
                "--only",
                &id,
                "--threads",
                "1",
                "--backend",
                &self.opts.backend_arg,
            ])
            .stdout(Stdio::from(file.try_clone()?))
            .stderr(Stdio::from(file))
            .spawn()
            .with_context(|| format!("starting {}", self.bin.display()))?;
        println!(
            "[{}/{} | {}] started {id} (log {})",
            self.done(),
            self.all.len(),
            clock(self.started.elapsed()),
            log.display()
        );
        Ok(Running {
            id,
            child,
            log,
            started: Instant::now(),
        })
    }

    /// Each running child's last log line.
    fn print_status(&self) {
        let (done, total) = (self.done(), self.all.len());
        for r in &self.running {
            let last = tail(&r.log, 1).pop().unwrap_or_default();
            println!(
                "[{done}/{total} | {}] {} ({}): {last}",
                clock(self.started.elapsed()),
                r.id,
                clock(r.started.elapsed())
            );
        }
    }

    /// Once no child runs: the failed experiments as the error, else whether all are done or
    /// which are left.
    fn finish(self) -> anyhow::Result<()> {
        if !self.failed.is_empty() {
            bail!(
                "experiments failed: {} (logs in {}); fix the cause and rerun the same command \
                 to resume",
                self.failed.join(", "),
                self.logs.display()
            );
        }
        let total = self.all.len();
        let left: Vec<String> = self
            .all
            .iter()
            .map(Experiment::id)
            .filter(|id| !is_done(&self.opts.out, id))
            .collect();
        if left.is_empty() {
            println!(
                "reproduce: all {total} experiments done in {}",
                clock(self.started.elapsed())
            );
        } else {
            println!(
                "reproduce: stopped with {} experiments left ({}); rerun the same command to \
                 resume",
                left.len(),
                left.join(", ")
            );
        }
        Ok(())
    }
}

fn clock(d: Duration) -> String {
    let s = d.as_secs();
    format!("{}h{:02}m{:02}s", s / 3600, s / 60 % 60, s % 60)
}

/// The last `n` non-empty lines of a log (progress-bar redraws split on `\r`).
fn tail(path: &Path, n: usize) -> Vec<String> {
    let Ok(file) = std::fs::File::open(path) else {
        return vec![];
    };
    let lines: Vec<String> = BufReader::new(file)
        .lines()
        .map_while(|l| l.ok())
        .flat_map(|l| l.split('\r').map(str::to_string).collect::<Vec<_>>())
        .map(|l| l.trim().to_string())
        .filter(|l| !l.is_empty())
        .collect();
    lines[lines.len().saturating_sub(n)..].to_vec()
}

fn task_config(cfg: &ExperimentConfig, task: TaskName) -> ExperimentConfig {
    let mut c = cfg.clone();
    c.task = task;
    c
}
