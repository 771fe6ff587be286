//! `reproduce.md`, `reproduce.json` and `report.md` byte for byte, on inputs that fill every
//! table and section (with some cells missing), against the files in `tests/golden/`. After a
//! deliberate change of the output, `ACTGAZE_BLESS=1 cargo test -p actgaze-eval --test golden`
//! rewrites them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use actgaze_core::config::{Method, RelevanceEstimator, SimConfig};
use actgaze_core::convergence::Convergence;
use actgaze_core::run::write_json;
use actgaze_core::teacher::TeacherCeiling;
use actgaze_core::{Condition, ExperimentConfig, TaskName};
use actgaze_eval::failures::{CaptureRange, Failures};
use actgaze_eval::report::{
    Checkpoints, PValues, REPORT_SCHEMA, Records, Report, SgtTable, Success, SuccessTable,
};
use actgaze_eval::reproduction::{Done, Experiment, combine, marker, plan, to_markdown};
use actgaze_sim::{ContactError, EpisodeDiagnostics, EpisodeOutcome, Outcome, Phase};

/// Compares `actual` with `tests/golden/<name>`, or writes it there under `ACTGAZE_BLESS`.
fn check(name: &str, actual: &str) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/golden")
        .join(name);
    if std::env::var_os("ACTGAZE_BLESS").is_some() {
        std::fs::create_dir_all(path.parent().expect("golden dir")).expect("create golden dir");
        std::fs::write(&path, actual).expect("write golden file");
        return;
    }
    let expected = std::fs::read_to_string(&path).expect("golden file");
    assert!(
        expected == actual,
        "{name} differs from {}:\n{actual}",
        path.display()
    );
}

/// `n` episodes from `seed0`, the `k`-th a success when `success(k)`; the failures never touched
/// the target, the successes at a lateral error of 0.5 mm per `k + 1`.
fn episodes(seed0: u64, n: usize, success: impl Fn(usize) -> bool) -> Vec<EpisodeOutcome> {
    (0..n)
        .map(|k| {
            let ok = success(k);
            EpisodeOutcome {
                seed: seed0 + k as u64,
                success: ok,
                failure: None,
                steps: 50,
                diagnostics: EpisodeDiagnostics {
                    outcome: if ok {
                        Outcome::Success
                    } else {
                        Outcome::ALL[1 + k % (Outcome::ALL.len() - 1)]
                    },
                    furthest_phase: if ok { Phase::Align } else { Phase::Grasp },
                    closest_contact: ok.then_some(ContactError {
                        lateral_mm: 0.5 * (k + 1) as f32,
                        yaw_deg: 1.0,
                    }),
                    touches: usize::from(ok),
                    missed_closes: 0,
                    steps: 50,
                },
            }
        })
        .collect()
}

/// A success count with a made-up interval that tells the experiments apart.
fn success(successes: usize, episodes: usize, i: usize) -> Success {
    Success {
        successes,
        episodes,
        ci95: (0.01 * i as f64, 0.5 + 0.013 * i as f64),
    }
}

/// The `i`-th experiment's report: every number depends on `i`, and every third report has no
/// refined attention.
fn report(task: &str, condition: Condition, i: usize) -> Report {
    let f = i as f64;
    Report {
        schema: REPORT_SCHEMA,
        task: task.into(),
        condition,
        episodes: 6,
        seeds: (0..6).collect(),
        s_gt: SgtTable {
            base_attention: Some(0.1 + 0.011 * f),
            gaze_head: Some(0.2 + 0.017 * f),
            refined_attention: (!i.is_multiple_of(3)).then_some(0.3 + 0.013 * f),
            teacher_dense: None,
            teacher_sampled: None,
            chance: 0.05,
            frames: 6 + i,
        },
        success: SuccessTable {
            actgaze: Some(success((i + 2) % 7, 6, i)),
            base: (i % 4 != 1).then(|| success(i % 5, 6, i + 1)),
        },
        p_values: PValues {
            actgaze_vs_base: Some(0.031 * (i % 9) as f64),
        },
        steps: BTreeMap::new(),
        checkpoints: Checkpoints::default(),
        failures: Failures::default(),
        stage1_convergence: None,
        method: Method::default(),
        execute_steps: None,
        teacher: None,
        pretrain_targets: None,
        wall_s: 0.0,
        backend: "test".into(),
    }
}

/// A scratch output directory, removed on drop.
struct Scratch(PathBuf);

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Every experiment of the smoke preset finished except `nocf-lego`, with reports from
/// [`report`], and ActGaze's episode records for Table III's paired tests (one baseline's of
/// another length, so that its test is missing).
fn full_output(cfg: &ExperimentConfig) -> Scratch {
    let out = std::env::temp_dir().join(format!("actgaze-golden-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let scratch = Scratch(out);
    let out = &scratch.0;
    for (i, exp) in plan(cfg).iter().enumerate() {
        if *exp == Experiment::NoCf(TaskName::Lego) {
            continue;
        }
        let rel = exp.report_path(cfg);
        let r = report(&exp.task(cfg).to_string(), exp.condition(), i);
        write_json(&out.join(&rel), &r).expect("report");
        if exp.task(cfg) == TaskName::Hose {
            let n = if i % 5 == 4 { 7 } else { 8 };
            let records = Records {
                episodes: [(
                    "actgaze".to_string(),
                    episodes(0, n, |k| (k * i).is_multiple_of(3)),
                )]
                .into_iter()
                .collect(),
                frames: Vec::new(),
                teacher: None,
            };
            write_json(&out.join(rel.replace(".json", "-records.json")), &records)
                .expect("records");
        }
        let done = Done {
            id: exp.id(),
            wall_s: 1.0 + 10.5 * i as f64,
            backend: "test".into(),
        };
        write_json(&marker(out, &exp.id()), &done).expect("marker");
    }
    scratch
}

#[test]
fn reproduce_md_and_json_are_pinned() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/smoke.toml");
    let cfg = ExperimentConfig::load(&path).expect("smoke preset");
    let out = full_output(&cfg);
    let c = combine(&cfg, &out.0);
    assert_eq!(c.pending, ["nocf-lego"]);
    check("reproduce.md", &to_markdown(&c));
    check(
        "reproduce.json",
        &serde_json::to_string_pretty(&c).expect("json"),
    );
}

/// A grounding baseline's report with every optional section: the teacher, the pretraining
/// targets, an `--execute-steps` override, Stage I's convergence with its warning, the
/// checkpoints and the failure table.
fn grounding_report() -> Report {
    let base = episodes(1_000_000, 9, |k| k.is_multiple_of(3));
    let ours = episodes(1_000_000, 9, |k| k.is_multiple_of(2));
    let all: BTreeMap<String, Vec<EpisodeOutcome>> =
        [("base".to_string(), base), ("actgaze".to_string(), ours)]
            .into_iter()
            .collect();
    let seeds: Vec<u64> = (0..9).map(|k| 1_000_000 + k).collect();
    let capture = CaptureRange::of_episodes(
        TaskName::Hose,
        Condition::Clutter,
        &seeds,
        &SimConfig::default(),
    );
    let curve: Vec<(usize, f64)> = (1..=10)
        .map(|k| (100 * k, 0.5 - 0.0001 * (100 * k) as f64))
        .collect();
    let teacher = TeacherCeiling {
        condition: Condition::Clutter,
        frames: 4,
        chance: 0.0625,
        dense: 0.41,
        dense_within_view: 0.33,
        dense_camera: 0.12,
        dense_by_estimator: [("loss_difference".to_string(), 0.41)]
            .into_iter()
            .collect(),
        sampled: 0.29,
        sampled_holds_relevant: 0.875,
        split_half: 0.64,
        estimator: RelevanceEstimator::LossDifference,
        candidates: 16,
        k: 4,
        draws: 2,
        wall_s: 3.0,
    };
    Report {
        s_gt: SgtTable {
            teacher_dense: Some(0.41),
            teacher_sampled: Some(0.29),
            ..report("hose", Condition::Clutter, 2).s_gt
        },
        success: SuccessTable {
            actgaze: Some(success(5, 9, 3)),
            base: Some(success(3, 9, 4)),
        },
        steps: [("stage1".to_string(), 1000), ("base".to_string(), 40)]
            .into_iter()
            .collect(),
        checkpoints: Checkpoints {
            base: Some("base".into()),
            gaze_head: None,
            actgaze: Some("cot".into()),
        },
        failures: Failures::of(&all, capture),
        stage1_convergence: Convergence::from_curve(&curve, 0.002, 1000),
        method: Method::CotGrounding,
        execute_steps: Some(4),
        teacher: Some(teacher),
        pretrain_targets: Some("objects".into()),
        wall_s: 12.4,
        episodes: seeds.len(),
        seeds,
        ..report("hose", Condition::Clutter, 2)
    }
}

#[test]
fn report_md_is_pinned() {
    let r = grounding_report();
    check("report.md", &actgaze_eval::report::to_markdown(&r));
    check(
        "report.json",
        &serde_json::to_string_pretty(&r).expect("json"),
    );
}
