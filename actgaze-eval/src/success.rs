//! Closed-loop success of a run's policies (Stage I, base, Stage III — whichever the run holds)
//! on one shared list of seeds, with Wilson intervals and exact McNemar tests between every pair,
//! written as a new JSON + Markdown report that never overwrites an earlier one.

use std::path::{Path, PathBuf};
use std::time::Instant;

use actgaze_core::run::{RunLayout, write_json};
use actgaze_core::{Condition, ExperimentConfig};
use actgaze_policy::{Policy, PolicyNetConfig};
use actgaze_sim::EpisodeOutcome;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::closed_loop::evaluate;
use crate::error::{EvalError, Result};
use crate::markdown::Table;
use crate::stats::{discordant, mcnemar_exact, wilson95};

/// Stage outputs evaluated when present, in report order.
pub const METHODS: [&str; 3] = ["stage1", "base", "stage3"];

/// Success of one policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MethodSuccess {
    /// `stage1`, `base`, `stage3` or `untrained`.
    pub method: String,
    /// Successful episodes.
    pub successes: usize,
    /// Episodes.
    pub episodes: usize,
    /// Wilson 95% interval of the success rate.
    pub ci95: (f64, f64),
    /// One outcome per seed, in seed order.
    pub outcomes: Vec<EpisodeOutcome>,
}

/// An exact McNemar test between two methods on the same episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairedTest {
    /// First method.
    pub a: String,
    /// Second method.
    pub b: String,
    /// Episodes only `a` succeeded on.
    pub only_a: usize,
    /// Episodes only `b` succeeded on.
    pub only_b: usize,
    /// Two-sided exact p-value.
    pub p_value: f64,
}

/// A success report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuccessReport {
    /// Task.
    pub task: String,
    /// Condition.
    pub condition: Condition,
    /// The seeds every method met.
    pub seeds: Vec<u64>,
    /// Per-method results.
    pub methods: Vec<MethodSuccess>,
    /// Pairwise tests.
    pub tests: Vec<PairedTest>,
    /// Wall time, seconds.
    pub wall_s: f64,
}

/// Summarizes outcomes of one method.
pub fn summarize(method: &str, outcomes: Vec<EpisodeOutcome>) -> MethodSuccess {
    let successes = outcomes.iter().filter(|o| o.success).count();
    MethodSuccess {
        method: method.to_string(),
        successes,
        episodes: outcomes.len(),
        ci95: wilson95(successes, outcomes.len()),
        outcomes,
    }
}

/// Pairwise exact McNemar tests between all methods.
pub fn paired_tests(methods: &[MethodSuccess]) -> Vec<PairedTest> {
    let mut tests = Vec::new();
    for (i, a) in methods.iter().enumerate() {
        for b in &methods[i + 1..] {
            let sa: Vec<bool> = a.outcomes.iter().map(|o| o.success).collect();
            let sb: Vec<bool> = b.outcomes.iter().map(|o| o.success).collect();
            let (only_a, only_b) = discordant(&sa, &sb);
            tests.push(PairedTest {
                a: a.method.clone(),
                b: b.method.clone(),
                only_a,
                only_b,
                p_value: mcnemar_exact(only_a, only_b),
            });
        }
    }
    tests
}

/// Evaluates every stage output `run` holds (and, with `untrained`, a freshly initialized
/// policy of the same shape) on `seeds` under `condition`.
///
/// # Errors
/// [`EvalError::Run`] when the run holds no policy; checkpoint, simulator and policy errors.
pub fn evaluate_run(
    run_dir: &Path,
    condition: Condition,
    seeds: &[u64],
    device: &Device,
    untrained: bool,
) -> Result<SuccessReport> {
    let started = Instant::now();
    let run = RunLayout::new(run_dir);
    let cfg = ExperimentConfig::load(&run.config())?;
    let parallel = cfg.eval.parallel_envs;
    let mut methods = Vec::new();
    let mut template: Option<(
        PolicyNetConfig,
        actgaze_policy::Tokenizer,
        actgaze_core::NormStats,
    )> = None;
    for name in METHODS {
        let (weights, meta) = (run.checkpoint(name), run.checkpoint_meta(name));
        if !meta.is_file() {
            continue;
        }
        let mut policy = Policy::load(&weights, &meta, device, cfg.seed)?.with_kernels(cfg.kernels);
        template = Some((
            policy.config().clone(),
            policy.tokenizer().clone(),
            policy.norm().clone(),
        ));
        let outcomes = evaluate(&mut policy, cfg.task, condition, seeds, &cfg.sim, parallel)?;
        methods.push(summarize(name, outcomes));
    }
    let Some((net_cfg, tokenizer, norm)) = template else {
        return Err(EvalError::Run {
            path: run_dir.to_path_buf(),
            reason: "holds no policy checkpoint (stage1, base or stage3): train first".into(),
        });
    };
    if untrained {
        let net = actgaze_vision::init_seeded(device, cfg.seed.wrapping_add(1), |host| {
            Ok::<_, EvalError>(net_cfg.init(host)?.with_kernels(cfg.kernels))
        })?;
        let mut policy = Policy::new(&net, net_cfg, tokenizer, norm, cfg.seed)?;
        let outcomes = evaluate(&mut policy, cfg.task, condition, seeds, &cfg.sim, parallel)?;
        methods.push(summarize("untrained", outcomes));
    }
    let tests = paired_tests(&methods);
    Ok(SuccessReport {
        task: cfg.task.to_string(),
        condition,
        seeds: seeds.to_vec(),
        methods,
        tests,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// The report as a Markdown table.
pub fn to_markdown(r: &SuccessReport) -> String {
    let mut s = format!(
        "# Closed-loop success: {} ({}), seeds {}..={} ({} episodes)\n\n",
        r.task,
        r.condition,
        r.seeds.first().copied().unwrap_or(0),
        r.seeds.last().copied().unwrap_or(0),
        r.seeds.len()
    );
    let mut methods = Table::new(["method", "success", "rate", "Wilson 95%"]);
    for m in &r.methods {
        methods.row([
            m.method.clone(),
            format!("{}/{}", m.successes, m.episodes),
            format!(
                "{:.1}%",
                100.0 * m.successes as f64 / m.episodes.max(1) as f64
            ),
            format!("[{:.1}%, {:.1}%]", 100.0 * m.ci95.0, 100.0 * m.ci95.1),
        ]);
    }
    s.push_str(&methods.to_string());
    if !r.tests.is_empty() {
        let mut tests = Table::new(["pair", "only first", "only second", "exact McNemar p"]);
        for t in &r.tests {
            tests.row([
                format!("{} vs {}", t.a, t.b),
                t.only_a.to_string(),
                t.only_b.to_string(),
                format!("{:.4}", t.p_value),
            ]);
        }
        s.push_str(&format!("\n{tests}"));
    }
    s
}

/// Writes the report as `<stem>.json` and `<stem>.md` in `run_dir`, adding `-2`, `-3`, ... to
/// the stem when a report of that name exists, so earlier reports are never overwritten.
/// Returns the JSON path.
///
/// # Errors
/// Write errors naming the file.
pub fn write_new(run_dir: &Path, stem: &str, report: &SuccessReport) -> Result<PathBuf> {
    let mut name = stem.to_string();
    let mut k = 2;
    while run_dir.join(format!("{name}.json")).exists()
        || run_dir.join(format!("{name}.md")).exists()
    {
        name = format!("{stem}-{k}");
        k += 1;
    }
    let json = run_dir.join(format!("{name}.json"));
    write_json(&json, report)?;
    actgaze_core::run::atomic_write(
        &run_dir.join(format!("{name}.md")),
        to_markdown(report).as_bytes(),
    )?;
    Ok(json)
}
