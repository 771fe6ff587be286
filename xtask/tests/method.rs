//! `cargo xtask train --method cot_grounding` on the smoke preset: Stage I, no Stage II, the
//! base and the CoT-grounding baseline, and a report with the baseline in ActGaze's place.

use actgaze_core::config::Method;
use actgaze_core::run::read_json;
use actgaze_eval::report::Report;

mod common;

#[test]
fn train_runs_a_grounding_baseline_in_place_of_stage_ii_and_iii() {
    let dir = common::scratch("method");
    let config = common::smoke_config(&dir);
    let out = dir.join("run");
    let (output, text) = common::output(
        common::xtask()
            .args([
                "train",
                "--backend",
                "cpu",
                "--method",
                "cot_grounding",
                "--config",
            ])
            .arg(&config)
            .arg("--out")
            .arg(&out),
    );
    assert!(output.status.success(), "train failed:\n{text}");
    assert!(text.contains("stage2: skipped"), "{text}");
    for name in ["stage1", "base", "cot"] {
        assert!(out.join(format!("{name}.json")).is_file(), "{name}");
    }
    assert!(!out.join("gaze.json").exists(), "no gaze head");
    assert!(!out.join("stage3.json").exists(), "no Stage III");
    let report: Report = read_json(&out.join("report.json")).expect("report");
    assert_eq!(report.method, Method::CotGrounding);
    assert_eq!(report.checkpoints.actgaze.as_deref(), Some("cot"));
    assert!(report.success.actgaze.is_some() && report.success.base.is_some());
    assert!(report.s_gt.refined_attention.is_some());
    let md = std::fs::read_to_string(out.join("report.md")).expect("md");
    assert!(md.contains("| cot_grounding |"), "{md}");
    std::fs::remove_dir_all(&dir).ok();
}
