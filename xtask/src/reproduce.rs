//! `cargo xtask reproduce`: the paper's experiments on the simulator, in one resumable command
//! that writes one combined report (`reproduce.md`, `reproduce.json`).
//!
//! The experiments (ids in brackets; each writes its own run directory under the output
//! directory and, when finished, a marker `done/<id>.json`):
//!
//! | table | experiment |
//! |---|---|
//! | I, II | `main-<task>`: the standard pipeline (Stage I, II, base, III, clean report) per task |
//! | ablation | `nocf-<task>`: Stage II without counterfactual supervision (the head learns only through the frozen policy's action loss on tokens rescaled by its map, `actgaze_train::stage2::Supervision::ActionOnly`), then Stage III with that head; Stage I and base are `main-<task>`'s |
//! | ablation | `joint-<task>`: no staged training (`actgaze_train::joint`) |
//! | robustness | `robust-<condition>`: `main-<task>`'s base and ActGaze under a condition |
//! | refinement | `round-<k>`, k >= 2: Stage II and III again from round k-1's policy (`rounds-<task>/`); round 0 is the base, round 1 the standard ActGaze run |
//!
//! Experiments run as child processes of this binary (`--only <id>`), `reproduce.jobs` at once,
//! each with one compute thread (burn-flex gains nothing from a second thread at these sizes,
//! so two experiments at once finish about twice as fast). Every number depends only on the
//! config and the seed, not on scheduling. Interrupt it at any time: the same command skips
//! the finished experiments and resumes the others from their last checkpoints. The binary is
//! copied into the output directory first, so rebuilding the workspace meanwhile cannot mix
//! versions.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use actgaze_core::Stage;
use actgaze_core::run::{RunLayout, atomic_write, read_json, write_json};
use actgaze_core::stage::{BASE, JOINT, JOINT_GAZE, STAGE1, STAGE3};
use actgaze_core::{Condition, ExperimentConfig, TaskName};
use actgaze_eval::report::{Methods, Report, Success, evaluate_and_report};
use actgaze_train::recipe;
use actgaze_train::{RunInfo, TrainContext};
use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};

use crate::backend::SelectedBackend;
use crate::commands::{ALL, git_commit, train};

/// One experiment of the reproduction.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Experiment {
    /// The standard pipeline on a task.
    Main(TaskName),
    /// Without counterfactual supervision.
    NoCf(TaskName),
    /// Without staged training.
    Joint(TaskName),
    /// The robustness task's policies under a condition.
    Robust(Condition),
    /// Refinement round `k >= 2`.
    Round(usize),
}

impl Experiment {
    /// The id: directory, marker and log name.
    pub fn id(&self) -> String {
        match self {
            Experiment::Main(t) => format!("main-{t}"),
            Experiment::NoCf(t) => format!("nocf-{t}"),
            Experiment::Joint(t) => format!("joint-{t}"),
            Experiment::Robust(c) => format!("robust-{c}"),
            Experiment::Round(k) => format!("round-{k}"),
        }
    }

    /// The experiments whose outputs this one reads.
    fn deps(&self, cfg: &ExperimentConfig) -> Vec<String> {
        match self {
            Experiment::Main(_) | Experiment::Joint(_) => vec![],
            Experiment::NoCf(t) => vec![Experiment::Main(*t).id()],
            Experiment::Robust(_) => vec![Experiment::Main(cfg.reproduce.robustness_task).id()],
            Experiment::Round(2) => vec![Experiment::Main(cfg.reproduce.refinement_task).id()],
            Experiment::Round(k) => vec![Experiment::Round(k - 1).id()],
        }
    }
}

/// Every experiment of `cfg`, in scheduling priority: the long chains first (the refinement
/// task's main run and its rounds, the joint ablations), then the rest.
pub fn plan(cfg: &ExperimentConfig) -> Vec<Experiment> {
    let r = &cfg.reproduce;
    let mut mains = vec![r.refinement_task];
    for t in r.ablation_tasks.iter().chain(&cfg.tasks) {
        mains.push(*t);
    }
    mains.push(r.robustness_task);
    let mut seen = Vec::new();
    mains.retain(|t| {
        let new = !seen.contains(t);
        seen.push(*t);
        new
    });
    let mut out = vec![Experiment::Main(mains[0])];
    out.extend((2..=r.rounds).map(Experiment::Round));
    for t in &r.ablation_tasks {
        out.push(Experiment::Joint(*t));
    }
    for t in &mains[1..] {
        out.push(Experiment::Main(*t));
    }
    for t in &r.ablation_tasks {
        out.push(Experiment::NoCf(*t));
    }
    for c in &cfg.eval.conditions {
        if *c != Condition::Clean {
            out.push(Experiment::Robust(*c));
        }
    }
    out
}

/// Options of `cargo xtask reproduce`.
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

/// The marker of a finished experiment.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Done {
    id: String,
    wall_s: f64,
    backend: String,
}

fn marker(out: &Path, id: &str) -> PathBuf {
    out.join("done").join(format!("{id}.json"))
}

fn is_done(out: &Path, id: &str) -> bool {
    marker(out, id).is_file()
}

const SAVED_CONFIG: &str = "reproduce-config.toml";

/// `cargo xtask reproduce`.
///
/// # Errors
/// Config, training, evaluation and I/O errors; a failed experiment (named, with its log).
pub fn run(opts: &Options, backend: &SelectedBackend) -> anyhow::Result<()> {
    let saved = opts.out.join(SAVED_CONFIG);
    let cfg = if let Some(id) = &opts.only {
        let cfg = ExperimentConfig::load(&saved)?;
        return run_one(&cfg, &opts.out, id, backend);
    } else {
        let cfg = ExperimentConfig::load(&opts.config)?;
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

fn schedule(
    cfg: &ExperimentConfig,
    opts: &Options,
    backend: &SelectedBackend,
) -> anyhow::Result<()> {
    let all = plan(cfg);
    let out = &opts.out;
    let jobs = opts.jobs.unwrap_or(cfg.reproduce.jobs).max(1);
    let logs = out.join("logs");
    std::fs::create_dir_all(&logs)?;
    std::fs::create_dir_all(out.join("done"))?;
    // A private copy of this binary, so a rebuild during the reproduction changes nothing.
    let exe = std::env::current_exe().context("locating the xtask binary")?;
    let bin = out.join(".bin").join("xtask");
    std::fs::create_dir_all(bin.parent().expect("has a parent"))?;
    let tmp = bin.with_extension("tmp");
    std::fs::copy(&exe, &tmp)
        .with_context(|| format!("copying {} to {}", exe.display(), tmp.display()))?;
    std::fs::rename(&tmp, &bin)?;

    // Demonstrations first, one task at a time: children of the same task must not race to
    // generate the same dataset.
    let mut tasks: Vec<TaskName> = Vec::new();
    for e in &all {
        let t = match e {
            Experiment::Main(t) | Experiment::NoCf(t) | Experiment::Joint(t) => *t,
            Experiment::Robust(_) => cfg.reproduce.robustness_task,
            Experiment::Round(_) => cfg.reproduce.refinement_task,
        };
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

    let started = Instant::now();
    let total = all.len();
    let done_at_start = all.iter().filter(|e| is_done(out, &e.id())).count();
    println!(
        "reproduce: {total} experiments ({done_at_start} already done), {jobs} at a time, \
         backend {}, output {}",
        backend.name,
        out.display()
    );
    let mut running: Vec<Running> = Vec::new();
    let mut launched = 0usize;
    let mut failed: Vec<String> = Vec::new();
    let mut last_status = Instant::now();
    loop {
        // Reap finished children.
        let mut i = 0;
        while i < running.len() {
            if let Some(status) = running[i].child.try_wait()? {
                let r = running.remove(i);
                let ok = status.success() && is_done(out, &r.id);
                let done = all.iter().filter(|e| is_done(out, &e.id())).count();
                println!(
                    "[{done}/{total} | {}] {} {} in {}",
                    clock(started.elapsed()),
                    r.id,
                    if ok { "finished" } else { "FAILED" },
                    clock(r.started.elapsed())
                );
                if !ok {
                    println!("  last lines of {}:", r.log.display());
                    for line in tail(&r.log, 8) {
                        println!("  | {line}");
                    }
                    failed.push(r.id);
                } else {
                    write_combined(cfg, out)?;
                }
            } else {
                i += 1;
            }
        }
        // Launch ready experiments.
        let stop = opts.stop_after.is_some_and(|n| launched >= n);
        while failed.is_empty() && !stop && running.len() < jobs {
            let busy: Vec<&str> = running.iter().map(|r| r.id.as_str()).collect();
            let next = all.iter().find(|e| {
                let id = e.id();
                !is_done(out, &id)
                    && !busy.contains(&id.as_str())
                    && e.deps(cfg).iter().all(|d| is_done(out, d))
            });
            let Some(next) = next else { break };
            if opts.stop_after.is_some_and(|n| launched >= n) {
                break;
            }
            let id = next.id();
            let log = logs.join(format!("{id}.log"));
            let file = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(&log)
                .with_context(|| format!("opening {}", log.display()))?;
            let child = Command::new(&bin)
                .args(["reproduce", "--out"])
                .arg(out)
                .args([
                    "--only",
                    &id,
                    "--threads",
                    "1",
                    "--backend",
                    &opts.backend_arg,
                ])
                .stdout(Stdio::from(file.try_clone()?))
                .stderr(Stdio::from(file))
                .spawn()
                .with_context(|| format!("starting {}", bin.display()))?;
            println!(
                "[{}/{total} | {}] started {id} (log {})",
                all.iter().filter(|e| is_done(out, &e.id())).count(),
                clock(started.elapsed()),
                log.display()
            );
            running.push(Running {
                id,
                child,
                log,
                started: Instant::now(),
            });
            launched += 1;
        }
        if running.is_empty() {
            break;
        }
        if last_status.elapsed() >= Duration::from_secs(60) {
            last_status = Instant::now();
            let done = all.iter().filter(|e| is_done(out, &e.id())).count();
            for r in &running {
                let last = tail(&r.log, 1).pop().unwrap_or_default();
                println!(
                    "[{done}/{total} | {}] {} ({}): {last}",
                    clock(started.elapsed()),
                    r.id,
                    clock(r.started.elapsed())
                );
            }
        }
        std::thread::sleep(Duration::from_millis(500));
    }
    if !failed.is_empty() {
        bail!(
            "experiments failed: {} (logs in {}); fix the cause and rerun the same command to \
             resume",
            failed.join(", "),
            logs.display()
        );
    }
    let left: Vec<String> = all
        .iter()
        .map(Experiment::id)
        .filter(|id| !is_done(out, id))
        .collect();
    if left.is_empty() {
        println!(
            "reproduce: all {total} experiments done in {}",
            clock(started.elapsed())
        );
    } else {
        println!(
            "reproduce: stopped with {} experiments left ({}); rerun the same command to resume",
            left.len(),
            left.join(", ")
        );
    }
    Ok(())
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

fn run_info(backend: &SelectedBackend) -> RunInfo {
    RunInfo {
        git_commit: git_commit(),
        backend: backend.name.into(),
        device: backend.description.clone(),
        threads: backend.threads,
    }
}

/// Copies checkpoint `from` of run `src` to `to` in run `dst` (weights and JSON, each written
/// atomically) unless `dst` already has it.
fn copy_checkpoint(src: &RunLayout, from: &str, dst: &RunLayout, to: &str) -> anyhow::Result<()> {
    if dst.checkpoint_meta(to).is_file() {
        return Ok(());
    }
    for (a, b) in [
        (src.checkpoint(from), dst.checkpoint(to)),
        (src.checkpoint_meta(from), dst.checkpoint_meta(to)),
    ] {
        let bytes = std::fs::read(&a).with_context(|| format!("reading {}", a.display()))?;
        atomic_write(&b, &bytes)?;
    }
    Ok(())
}

fn seeds(cfg: &ExperimentConfig) -> anyhow::Result<Vec<u64>> {
    Ok(actgaze_sim::eval_seeds(
        cfg.eval.seed_start,
        cfg.eval.episodes,
    )?)
}

fn report(
    dir: &Path,
    stem: &str,
    condition: Condition,
    cfg: &ExperimentConfig,
    methods: &Methods,
    backend: &SelectedBackend,
) -> anyhow::Result<()> {
    if dir.join(format!("{stem}.json")).is_file() {
        return Ok(());
    }
    let (r, path) = evaluate_and_report(
        dir,
        stem,
        condition,
        &seeds(cfg)?,
        methods,
        &backend.device,
        backend.name,
    )?;
    println!("{}", actgaze_eval::report::to_markdown(&r));
    println!("wrote {}", path.display());
    Ok(())
}

/// Runs one experiment in this process and writes its marker.
fn run_one(
    cfg: &ExperimentConfig,
    out: &Path,
    id: &str,
    backend: &SelectedBackend,
) -> anyhow::Result<()> {
    let started = Instant::now();
    let Some(exp) = plan(cfg).into_iter().find(|e| e.id() == id) else {
        bail!(
            "--only {id}: no such experiment (the plan has {})",
            plan(cfg)
                .iter()
                .map(Experiment::id)
                .collect::<Vec<_>>()
                .join(", ")
        );
    };
    for d in exp.deps(cfg) {
        if !is_done(out, &d) {
            bail!("{id} needs {d}, which has not finished");
        }
    }
    println!("{}", backend.banner());
    let info = run_info(backend);
    let r = &cfg.reproduce;
    match &exp {
        Experiment::Main(task) => {
            let c = task_config(cfg, *task);
            train(c, &out.join(id), &ALL, true, backend)?;
        }
        Experiment::NoCf(task) => {
            let c = task_config(cfg, *task);
            let dir = out.join(id);
            let mut ctx =
                TrainContext::prepare(c.clone(), &dir, backend.device.clone(), &info, true, true)?;
            let main = RunLayout::new(out.join(Experiment::Main(*task).id()));
            copy_checkpoint(&main, STAGE1, &ctx.run, STAGE1)?;
            copy_checkpoint(&main, BASE, &ctx.run, BASE)?;
            recipe::ensure(&mut ctx, Stage::GazeActionOnly, true)?;
            recipe::ensure(&mut ctx, Stage::Refine { round: 1 }, true)?;
            let mut methods = Methods::standard(&dir);
            methods.skip_base_episodes = true;
            report(&dir, "report", Condition::Clean, &c, &methods, backend)?;
        }
        Experiment::Joint(task) => {
            let c = task_config(cfg, *task);
            let dir = out.join(id);
            let mut ctx =
                TrainContext::prepare(c.clone(), &dir, backend.device.clone(), &info, true, true)?;
            recipe::ensure(&mut ctx, Stage::Joint, true)?;
            let methods = Methods {
                base: None,
                gaze: Some((JOINT_GAZE.into(), JOINT.into())),
                refined: Some(JOINT.into()),
                skip_base_episodes: true,
            };
            report(&dir, "report", Condition::Clean, &c, &methods, backend)?;
        }
        Experiment::Robust(condition) => {
            let c = task_config(cfg, r.robustness_task);
            let dir = out.join(Experiment::Main(r.robustness_task).id());
            report(
                &dir,
                &format!("report-{condition}"),
                *condition,
                &c,
                &Methods::standard(&dir),
                backend,
            )?;
        }
        Experiment::Round(k) => {
            let c = task_config(cfg, r.refinement_task);
            let dir = out.join(format!("rounds-{}", r.refinement_task));
            let mut ctx =
                TrainContext::prepare(c.clone(), &dir, backend.device.clone(), &info, true, true)?;
            let (gaze, refine) = (Stage::Gaze { round: *k }, Stage::Refine { round: *k });
            if *k == 2 {
                let main = RunLayout::new(out.join(Experiment::Main(r.refinement_task).id()));
                copy_checkpoint(&main, STAGE3, &ctx.run, &refine.source())?;
            }
            recipe::ensure(&mut ctx, gaze, true)?;
            recipe::ensure(&mut ctx, refine, true)?;
            let methods = Methods {
                base: None,
                gaze: Some((gaze.output(), gaze.source())),
                refined: Some(refine.output()),
                skip_base_episodes: true,
            };
            report(
                &dir,
                &format!("report-r{k}"),
                Condition::Clean,
                &c,
                &methods,
                backend,
            )?;
        }
    }
    if let Some(dir) = match &exp {
        Experiment::Robust(_) => None,
        Experiment::Round(_) => Some(out.join(format!("rounds-{}", r.refinement_task))),
        _ => Some(out.join(id)),
    } {
        crate::commands::loss_curves(&dir);
    }
    write_json(
        &marker(out, id),
        &Done {
            id: id.to_string(),
            wall_s: started.elapsed().as_secs_f64(),
            backend: backend.name.into(),
        },
    )?;
    println!("{id}: done in {:.0} s", started.elapsed().as_secs_f64());
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// The combined report.

/// A success cell of a combined table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    /// Successful episodes.
    pub successes: usize,
    /// Episodes.
    pub episodes: usize,
    /// Wilson 95% interval.
    pub ci95: (f64, f64),
}

impl From<&Success> for Cell {
    fn from(s: &Success) -> Self {
        Cell {
            successes: s.successes,
            episodes: s.episodes,
            ci95: s.ci95,
        }
    }
}

/// A row of Table I.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SgtRow {
    /// Task.
    pub task: String,
    /// S_GT per map (`base_attention`, `gaze_head`, `refined_attention`, `chance`, `frames`).
    pub s_gt: BTreeMap<String, f64>,
}

/// A row of Table II.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuccessRow {
    /// Task.
    pub task: String,
    /// Base policy.
    pub base: Option<Cell>,
    /// ActGaze.
    pub actgaze: Option<Cell>,
    /// Exact McNemar p of ActGaze against base on the same episodes.
    pub p: Option<f64>,
}

/// A cell of the ablation or robustness table: success and, where computed, S_GT.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VariantCell {
    /// Method (`w/o CF supervision`, `w/o staged training`, `ActGaze`, `base`).
    pub method: String,
    /// Task or condition.
    pub column: String,
    /// Success.
    pub success: Cell,
    /// S_GT of the variant's gaze head.
    pub s_gt_gaze: Option<f64>,
    /// S_GT of the variant's policy attention.
    pub s_gt_attention: Option<f64>,
}

/// A row of the iterative-refinement table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoundRow {
    /// Round (0 = base policy, 1 = ActGaze).
    pub round: usize,
    /// S_GT of the round's gaze head (none in round 0).
    pub s_gt_gaze: Option<f64>,
    /// S_GT of the round's policy attention.
    pub s_gt_attention: Option<f64>,
    /// Success of the round's policy.
    pub success: Option<Cell>,
}

/// `reproduce.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Combined {
    /// Preset name.
    pub preset: String,
    /// Experiments finished.
    pub done: Vec<String>,
    /// Experiments not (yet) finished; their cells are missing.
    pub pending: Vec<String>,
    /// Table I (S_GT).
    pub table1: Vec<SgtRow>,
    /// Table II (success, base against ActGaze).
    pub table2: Vec<SuccessRow>,
    /// Ablation cells.
    pub ablation: Vec<VariantCell>,
    /// Robustness cells.
    pub robustness: Vec<VariantCell>,
    /// Iterative refinement.
    pub rounds: Vec<RoundRow>,
    /// The report file behind each experiment's numbers (relative to the output directory).
    pub sources: BTreeMap<String, String>,
    /// Wall time of each finished experiment, seconds.
    pub wall_s: BTreeMap<String, f64>,
}

fn load_report(out: &Path, rel: &str) -> Option<Report> {
    read_json(&out.join(rel)).ok()
}

/// Builds the combined tables from the finished experiments' reports.
pub fn combine(cfg: &ExperimentConfig, out: &Path) -> Combined {
    let all = plan(cfg);
    let (done, pending): (Vec<String>, Vec<String>) = all
        .iter()
        .map(Experiment::id)
        .partition(|id| is_done(out, id));
    let mut sources = BTreeMap::new();
    let mut get = |exp: &str, rel: String| -> Option<Report> {
        if !is_done(out, exp) {
            return None;
        }
        let r = load_report(out, &rel)?;
        sources.insert(exp.to_string(), rel);
        Some(r)
    };
    let r = &cfg.reproduce;
    let main = |t: TaskName| format!("main-{t}");
    let mut table1 = Vec::new();
    let mut table2 = Vec::new();
    let mut main_reports: BTreeMap<TaskName, Report> = BTreeMap::new();
    let mut main_tasks: Vec<TaskName> = cfg.tasks.clone();
    for t in r
        .ablation_tasks
        .iter()
        .chain([&r.robustness_task, &r.refinement_task])
    {
        if !main_tasks.contains(t) {
            main_tasks.push(*t);
        }
    }
    for t in &main_tasks {
        if let Some(rep) = get(&main(*t), format!("{}/report.json", main(*t))) {
            main_reports.insert(*t, rep);
        }
    }
    for t in &cfg.tasks {
        let rep = main_reports.get(t);
        table1.push(SgtRow {
            task: t.to_string(),
            s_gt: rep.map(|r| r.s_gt.clone()).unwrap_or_default(),
        });
        table2.push(SuccessRow {
            task: t.to_string(),
            base: rep.and_then(|r| r.success.get("base")).map(Cell::from),
            actgaze: rep.and_then(|r| r.success.get("actgaze")).map(Cell::from),
            p: rep.and_then(|r| r.p_values.get("actgaze_vs_base").copied()),
        });
    }
    let variant = |method: &str, column: String, rep: &Report, label: &str| {
        rep.success.get(label).map(|s| VariantCell {
            method: method.into(),
            column,
            success: Cell::from(s),
            // The base has no gaze head of its own (the report's head belongs to ActGaze).
            s_gt_gaze: if label == "base" {
                None
            } else {
                rep.s_gt.get("gaze_head").copied()
            },
            s_gt_attention: rep
                .s_gt
                .get(if label == "base" {
                    "base_attention"
                } else {
                    "refined_attention"
                })
                .copied(),
        })
    };
    let mut ablation = Vec::new();
    for t in &r.ablation_tasks {
        let nocf = Experiment::NoCf(*t).id();
        let joint = Experiment::Joint(*t).id();
        if let Some(rep) = get(&nocf, format!("{nocf}/report.json")) {
            ablation.extend(variant(
                "w/o CF supervision",
                t.to_string(),
                &rep,
                "actgaze",
            ));
        }
        if let Some(rep) = get(&joint, format!("{joint}/report.json")) {
            ablation.extend(variant(
                "w/o staged training",
                t.to_string(),
                &rep,
                "actgaze",
            ));
        }
        if let Some(rep) = main_reports.get(t) {
            ablation.extend(variant("ActGaze", t.to_string(), rep, "actgaze"));
        }
    }
    let mut robustness = Vec::new();
    for c in &cfg.eval.conditions {
        let rep = if *c == Condition::Clean {
            main_reports.get(&r.robustness_task).cloned()
        } else {
            let id = Experiment::Robust(*c).id();
            get(&id, format!("{}/report-{c}.json", main(r.robustness_task)))
        };
        if let Some(rep) = rep {
            robustness.extend(variant("base", c.to_string(), &rep, "base"));
            robustness.extend(variant("ActGaze", c.to_string(), &rep, "actgaze"));
        }
    }
    let mut rounds = Vec::new();
    let ft = main_reports.get(&r.refinement_task);
    rounds.push(RoundRow {
        round: 0,
        s_gt_gaze: None,
        s_gt_attention: ft.and_then(|r| r.s_gt.get("base_attention").copied()),
        success: ft.and_then(|r| r.success.get("base")).map(Cell::from),
    });
    rounds.push(RoundRow {
        round: 1,
        s_gt_gaze: ft.and_then(|r| r.s_gt.get("gaze_head").copied()),
        s_gt_attention: ft.and_then(|r| r.s_gt.get("refined_attention").copied()),
        success: ft.and_then(|r| r.success.get("actgaze")).map(Cell::from),
    });
    for k in 2..=r.rounds {
        let id = Experiment::Round(k).id();
        let rep = get(
            &id,
            format!("rounds-{}/report-r{k}.json", r.refinement_task),
        );
        rounds.push(RoundRow {
            round: k,
            s_gt_gaze: rep.as_ref().and_then(|r| r.s_gt.get("gaze_head").copied()),
            s_gt_attention: rep
                .as_ref()
                .and_then(|r| r.s_gt.get("refined_attention").copied()),
            success: rep
                .as_ref()
                .and_then(|r| r.success.get("actgaze"))
                .map(Cell::from),
        });
    }
    let wall_s = done
        .iter()
        .filter_map(|id| {
            read_json::<Done>(&marker(out, id))
                .ok()
                .map(|d| (id.clone(), d.wall_s))
        })
        .collect();
    Combined {
        preset: cfg.name.clone(),
        done,
        pending,
        table1,
        table2,
        ablation,
        robustness,
        rounds,
        sources,
        wall_s,
    }
}

fn pct(v: Option<f64>) -> String {
    v.map_or("—".into(), |v| format!("{:.2}", 100.0 * v))
}

fn cell(c: Option<&Cell>) -> String {
    c.map_or("—".into(), |c| {
        format!(
            "{}/{} [{:.0}–{:.0}%]",
            c.successes,
            c.episodes,
            100.0 * c.ci95.0,
            100.0 * c.ci95.1
        )
    })
}

fn mean(values: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let v: Option<Vec<f64>> = values.collect();
    v.filter(|v| !v.is_empty())
        .map(|v| v.iter().sum::<f64>() / v.len() as f64)
}

fn rate(c: &Cell) -> f64 {
    c.successes as f64 / c.episodes.max(1) as f64
}

/// The combined report as Markdown, tables shaped like the paper's.
pub fn to_markdown(c: &Combined) -> String {
    let mut s = format!(
        "# ActGaze reproduction on the simulator (preset `{}`)\n\n",
        c.preset
    );
    if !c.pending.is_empty() {
        s.push_str(&format!(
            "**Partial:** {} experiments not finished ({}); their cells show —.\n\n",
            c.pending.len(),
            c.pending.join(", ")
        ));
    }
    s.push_str("## Table I: S_GT (%) on held-out expert frames\n\n");
    s.push_str("| task | base attention | gaze head | refined attention | chance | frames |\n|---|---|---|---|---|---|\n");
    let keys = ["base_attention", "gaze_head", "refined_attention", "chance"];
    for row in &c.table1 {
        s.push_str(&format!("| {} |", row.task));
        for k in keys {
            s.push_str(&format!(" {} |", pct(row.s_gt.get(k).copied())));
        }
        s.push_str(&format!(
            " {} |\n",
            row.s_gt
                .get("frames")
                .map_or("—".into(), |f| format!("{f:.0}"))
        ));
    }
    s.push_str("| **avg** |");
    for k in keys {
        s.push_str(&format!(
            " {} |",
            pct(mean(c.table1.iter().map(|r| r.s_gt.get(k).copied())))
        ));
    }
    s.push_str(" |\n\n");

    s.push_str(
        "## Table II: closed-loop success, base against ActGaze (paired seeds, Wilson 95%)\n\n",
    );
    s.push_str("| task | base | ActGaze | McNemar p |\n|---|---|---|---|\n");
    for row in &c.table2 {
        s.push_str(&format!(
            "| {} | {} | {} | {} |\n",
            row.task,
            cell(row.base.as_ref()),
            cell(row.actgaze.as_ref()),
            row.p.map_or("—".into(), |p| format!("{p:.3}"))
        ));
    }
    s.push_str(&format!(
        "| **avg** | {} | {} | |\n\n",
        pct(mean(c.table2.iter().map(|r| r.base.as_ref().map(rate)))),
        pct(mean(c.table2.iter().map(|r| r.actgaze.as_ref().map(rate))))
    ));

    let table = |s: &mut String,
                 title: &str,
                 cells: &[VariantCell],
                 methods: &[&str],
                 columns: &[String]| {
        s.push_str(&format!("## {title}\n\n| method |"));
        for col in columns {
            s.push_str(&format!(" {col} |"));
        }
        s.push_str(" avg | S_GT gaze / attention |\n|---|");
        for _ in columns {
            s.push_str("---|");
        }
        s.push_str("---|---|\n");
        for m in methods {
            s.push_str(&format!("| {m} |"));
            let found: Vec<Option<&VariantCell>> = columns
                .iter()
                .map(|col| cells.iter().find(|v| v.method == *m && v.column == *col))
                .collect();
            for f in &found {
                s.push_str(&format!(" {} |", cell(f.map(|v| &v.success))));
            }
            s.push_str(&format!(
                " {} |",
                pct(mean(found.iter().map(|f| f.map(|v| rate(&v.success)))))
            ));
            let sg: Vec<String> = found
                .iter()
                .map(|f| {
                    format!(
                        "{} / {}",
                        pct(f.and_then(|v| v.s_gt_gaze)),
                        pct(f.and_then(|v| v.s_gt_attention))
                    )
                })
                .collect();
            s.push_str(&format!(" {} |\n", sg.join("; ")));
        }
        s.push('\n');
    };
    let ablation_cols: Vec<String> =
        c.ablation
            .iter()
            .map(|v| v.column.clone())
            .fold(Vec::new(), |mut acc, col| {
                if !acc.contains(&col) {
                    acc.push(col);
                }
                acc
            });
    table(
        &mut s,
        "Ablation: closed-loop success",
        &c.ablation,
        &["w/o CF supervision", "w/o staged training", "ActGaze"],
        &ablation_cols,
    );
    let robust_cols: Vec<String> =
        c.robustness
            .iter()
            .map(|v| v.column.clone())
            .fold(Vec::new(), |mut acc, col| {
                if !acc.contains(&col) {
                    acc.push(col);
                }
                acc
            });
    table(
        &mut s,
        "Robustness: closed-loop success under visual conditions",
        &c.robustness,
        &["base", "ActGaze"],
        &robust_cols,
    );
    s.push_str("## Iterative refinement: S_GT (%) and success per round\n\n");
    s.push_str("| round | S_GT gaze | S_GT attention | success |\n|---|---|---|---|\n");
    for r in &c.rounds {
        s.push_str(&format!(
            "| {} | {} | {} | {} |\n",
            r.round,
            pct(r.s_gt_gaze),
            pct(r.s_gt_attention),
            cell(r.success.as_ref())
        ));
    }
    s.push_str("\nRound 0 is the base policy, round 1 the standard ActGaze run; S_GT attention is the round's policy attention.\n\n## Sources\n\n");
    for (id, src) in &c.sources {
        let wall = c
            .wall_s
            .get(id)
            .map_or(String::new(), |w| format!(" ({w:.0} s)"));
        s.push_str(&format!("- {id}: `{src}`{wall}\n"));
    }
    s
}

/// Writes `reproduce.json` and `reproduce.md` from what has finished.
///
/// # Errors
/// Write errors.
pub fn write_combined(cfg: &ExperimentConfig, out: &Path) -> anyhow::Result<(PathBuf, PathBuf)> {
    let c = combine(cfg, out);
    let (md, json) = (out.join("reproduce.md"), out.join("reproduce.json"));
    write_json(&json, &c)?;
    atomic_write(&md, to_markdown(&c).as_bytes())?;
    Ok((md, json))
}
