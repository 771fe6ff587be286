//! `cargo xtask reproduce` end to end on the smoke preset: it stops after a slice and resumes
//! without redoing finished experiments, and every number of the combined report comes from
//! an experiment's report, whose numbers are in turn recomputed from its saved records.

use std::collections::BTreeMap;
use std::path::Path;

use actgaze_core::run::read_json;
use actgaze_eval::report::{Records, Report, recompute_from_records};
use actgaze_eval::reproduction::Combined;

mod common;

fn reproduce(out: &Path, extra: &[&str]) -> std::process::Output {
    let (output, text) = common::output(
        common::xtask()
            .args([
                "reproduce",
                "--config",
                "configs/smoke.toml",
                "--backend",
                "cpu",
            ])
            .arg("--out")
            .arg(out)
            .args(extra),
    );
    assert!(output.status.success(), "reproduce failed:\n{text}");
    output
}

fn markers(out: &Path) -> BTreeMap<String, String> {
    std::fs::read_dir(out.join("done"))
        .map(|d| {
            d.filter_map(|e| e.ok())
                .map(|e| {
                    (
                        e.file_name().to_string_lossy().into_owned(),
                        std::fs::read_to_string(e.path()).expect("marker"),
                    )
                })
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn reproduce_stops_resumes_and_reports_only_recomputable_numbers() {
    let out = std::env::temp_dir().join(format!("actgaze-reproduce-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);

    let combined = stop_then_resume(&out);
    let reports = recomputed_reports(&out, &combined);
    check_tables_1_and_2(&out, &combined, &reports);
    check_ablation(&out, &combined, &reports);
    check_robustness_and_rounds(&combined, &reports);
    check_table3(&out, &combined, &reports);
    // Loss curves of every trained stage.
    for f in [
        "main-lego/loss-stage1.svg",
        "joint-lego/loss-joint.svg",
        "rounds-lego/loss-stage3-r2.svg",
    ] {
        assert!(out.join(f).is_file(), "{f}");
    }
    std::fs::remove_dir_all(&out).ok();
}

/// A slice of three experiments and a stop, then the same command finishing the rest
/// without redoing the finished ones; returns the combined report.
fn stop_then_resume(out: &Path) -> Combined {
    // A slice of three experiments, then a stop.
    reproduce(out, &["--stop-after", "3"]);
    let first = markers(out);
    assert_eq!(first.len(), 3, "three experiments finished: {first:?}");
    let partial: Combined = read_json(&out.join("reproduce.json")).expect("partial report");
    assert!(!partial.pending.is_empty());
    assert!(
        std::fs::read_to_string(out.join("reproduce.md"))
            .expect("md")
            .contains("Partial")
    );

    // The same command finishes the rest and leaves the finished ones alone.
    reproduce(out, &[]);
    let all = markers(out);
    for (name, text) in &first {
        assert_eq!(&all[name], text, "{name} was not redone");
    }
    let combined: Combined = read_json(&out.join("reproduce.json")).expect("report");
    assert!(combined.pending.is_empty());
    assert_eq!(all.len(), combined.done.len());
    combined
}

/// Every experiment's report, each checked to be recomputed from its records.
fn recomputed_reports(out: &Path, combined: &Combined) -> BTreeMap<String, Report> {
    let mut reports: BTreeMap<String, Report> = BTreeMap::new();
    for (id, rel) in &combined.sources {
        let report: Report = read_json(&out.join(rel)).expect("report json");
        let records: Records =
            read_json(&out.join(rel.replace(".json", "-records.json"))).expect("records");
        let (s_gt, success, p) = recompute_from_records(&records);
        assert_eq!(s_gt, report.s_gt, "{id}");
        assert_eq!(success, report.success, "{id}");
        assert_eq!(p, report.p_values, "{id}");
        reports.insert(id.clone(), report);
    }
    reports
}

/// Table I and II cells are the main runs' numbers, for all four tasks, and the paper-loss
/// column is the literal heads' (scored on the same frames, differing somewhere).
fn check_tables_1_and_2(out: &Path, combined: &Combined, reports: &BTreeMap<String, Report>) {
    assert_eq!(combined.table1.len(), 4);
    let mut literal_differs = false;
    for row in &combined.table1 {
        let main = &reports[&format!("main-{}", row.task)];
        assert_eq!(row.s_gt.as_ref(), Some(&main.s_gt), "{}", row.task);
        // The paper-loss column: a head trained with camera-mass weight 0 on the same Stage I
        // policy, scored on the same frames (same masks, so the same chance level).
        let literal = &reports[&format!("literal-{}", row.task)];
        assert!(row.gaze_head_paper_loss.is_some(), "{}", row.task);
        assert_eq!(row.gaze_head_paper_loss, literal.s_gt.gaze_head);
        assert_eq!(
            (literal.s_gt.chance, literal.s_gt.frames),
            (main.s_gt.chance, main.s_gt.frames)
        );
        assert_eq!(
            literal.checkpoints.gaze_head.as_deref(),
            Some("gaze on stage1")
        );
        assert!(literal.success.rows().is_empty(), "no closed-loop episodes");
        let config = std::fs::read_to_string(out.join(format!("literal-{}/config.toml", row.task)))
            .expect("literal config");
        assert!(config.contains("camera_mass_weight = 0.0"), "{config}");
        literal_differs |= row.gaze_head_paper_loss != main.s_gt.gaze_head;
        // Every main report carries Stage I's convergence, from its own curve.
        let c = main
            .stage1_convergence
            .as_ref()
            .expect("stage1 convergence");
        assert_eq!(c.steps, main.steps["stage1"], "{}", row.task);
        assert!(c.slope_per_1000.is_some(), "{}", row.task);
    }
    assert!(
        literal_differs,
        "the paper-loss heads score exactly as the default heads on every task"
    );
    for row in &combined.table2 {
        let main = &reports[&format!("main-{}", row.task)];
        assert_eq!(row.actgaze, main.success.actgaze);
        assert!(row.actgaze.is_some());
        assert_eq!(row.p, main.p_values.actgaze_vs_base);
    }
    let md = std::fs::read_to_string(out.join("reproduce.md")).expect("md");
    assert!(
        md.contains("gaze head (paper loss, camera-mass weight 0)"),
        "{md}"
    );
}

/// The ablation table is filled from its own experiments: its cells, the joint ablation's
/// budget, its note in reproduce.md and the w/o-CF head.
fn check_ablation(out: &Path, combined: &Combined, reports: &BTreeMap<String, Report>) {
    // A cell for each of the three methods on both tasks.
    for method in ["w/o CF supervision", "w/o staged training", "ActGaze"] {
        for task in ["straw", "lego"] {
            assert!(
                combined
                    .ablation
                    .iter()
                    .any(|c| c.method == method && c.column == task),
                "ablation cell {method} / {task}"
            );
        }
    }
    let joint = &reports["joint-lego"];
    let cell = combined
        .ablation
        .iter()
        .find(|c| c.method == "w/o staged training" && c.column == "lego")
        .expect("joint cell");
    assert_eq!(Some(&cell.success), joint.success.actgaze.as_ref());
    assert_eq!(joint.checkpoints.actgaze.as_deref(), Some("joint"));
    // The joint ablation's budget: the steps main-lego's Stage I took plus Stage III's.
    assert_eq!(joint.steps["stage1"], reports["main-lego"].steps["stage1"]);
    assert_eq!(
        joint.steps["joint"],
        reports["main-lego"].steps["stage1"] + reports["main-lego"].steps["stage3"]
    );
    let md = std::fs::read_to_string(out.join("reproduce.md")).expect("md");
    assert!(md.contains("is an interpretation"), "{md}");
    assert_eq!(
        reports["nocf-lego"].checkpoints.gaze_head.as_deref(),
        Some("gaze on stage1")
    );
}

/// The robustness table and the refinement rounds are filled from their own experiments, and
/// robustness S_GT is scored on frames rendered under clutter.
fn check_robustness_and_rounds(combined: &Combined, reports: &BTreeMap<String, Report>) {
    assert!(combined.robustness.iter().any(|c| c.column == "clutter"));
    let (robust, clean) = (&reports["robust-clutter"], &reports["main-lego"]);
    assert_eq!(robust.condition.as_str(), "clutter");
    // Robustness S_GT is scored on frames rendered under clutter: the same frames and masks
    // (the same chance level), other images, so the same policies' maps score differently.
    assert_eq!(
        (robust.s_gt.chance, robust.s_gt.frames),
        (clean.s_gt.chance, clean.s_gt.frames)
    );
    assert_ne!(
        robust.s_gt.base_attention, clean.s_gt.base_attention,
        "S_GT under clutter equals the clean S_GT: were the frames rendered clean?"
    );
    let clutter_base = combined
        .robustness
        .iter()
        .find(|c| c.method == "base" && c.column == "clutter")
        .expect("clutter base cell");
    assert_eq!(clutter_base.s_gt_attention, robust.s_gt.base_attention);
    assert_eq!(
        combined.rounds.len(),
        3,
        "rounds 0, 1, 2 of the smoke preset"
    );
    assert_eq!(
        combined.rounds[2].s_gt_attention,
        reports["round-2"].s_gt.refined_attention
    );
}

/// Table III on the smoke preset's grounding task: base, the four baselines, ActGaze; each
/// baseline's row is its own report's, tested in pairs against ActGaze's episodes.
fn check_table3(out: &Path, combined: &Combined, reports: &BTreeMap<String, Report>) {
    let hose: Vec<_> = combined
        .table3
        .iter()
        .filter(|r| r.task == "hose")
        .collect();
    assert_eq!(hose.len(), 6, "{hose:?}");
    for id in [
        "cot-hose",
        "cot-oracle-hose",
        "implicit-hose",
        "implicit-oracle-hose",
    ] {
        let rep = &reports[id];
        assert!(rep.method.grounding().is_some(), "{id}");
        assert_eq!(
            rep.episodes, reports["main-hose"].episodes,
            "{id}: same seeds"
        );
        assert_eq!(rep.seeds, reports["main-hose"].seeds, "{id}: same seeds");
    }
    for row in hose.iter().filter(|r| r.method.contains("grounding")) {
        assert!(row.success.is_some(), "{row:?}");
        assert!(row.p_vs_actgaze.is_some(), "{row:?}");
        assert!(row.s_gt_attention.is_some(), "{row:?}");
    }
    assert_eq!(
        reports["cot-oracle-hose"].checkpoints.actgaze.as_deref(),
        Some("cot-oracle")
    );
    assert!(
        std::fs::read_to_string(out.join("reproduce.md"))
            .expect("md")
            .contains("## Table III")
    );
}
