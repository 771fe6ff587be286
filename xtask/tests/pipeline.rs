//! The whole pipeline on the smoke preset, as `cargo xtask train --config configs/smoke.toml` runs
//! it: every stage, the report, and what each stage may and may not change.

use std::path::{Path, PathBuf};

use actgaze_core::{Condition, ExperimentConfig, Stage};
use actgaze_train::recipe::{self, Part};
use actgaze_train::stage_loop::summary_of;
use actgaze_train::{RunInfo, TrainContext};

use burn::tensor::Device;

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("actgaze-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

fn smoke(data: &Path) -> ExperimentConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/smoke.toml");
    let mut cfg = ExperimentConfig::load(&path).expect("smoke preset");
    cfg.data.dir = data.to_path_buf();
    cfg
}

fn info() -> RunInfo {
    RunInfo {
        git_commit: "test".into(),
        backend: "flex".into(),
        device: "cpu".into(),
        threads: 1,
    }
}

fn context(cfg: &ExperimentConfig, out: &Path, resume: bool) -> TrainContext {
    TrainContext::prepare(cfg.clone(), out, Device::flex(), &info(), resume, false)
        .expect("prepare")
}

fn read(path: PathBuf) -> Vec<u8> {
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn metric(run: &Path, stage: &str, key: &str) -> Vec<f64> {
    actgaze_train::metrics::read_stage(&run.join("metrics.jsonl"), stage)
        .expect("metrics")
        .iter()
        .filter_map(|m| {
            m.values()
                .into_iter()
                .find(|(k, _)| *k == key)
                .map(|(_, v)| v)
        })
        .collect()
}

#[test]
fn the_smoke_pipeline_writes_every_output_and_a_consistent_report() {
    let root = temp_dir("pipeline");
    let cfg = smoke(&root.join("data"));
    let out = root.join("run");
    let mut ctx = context(&cfg, &out, false);
    // The recipe `cargo xtask train` runs, one part at a time.
    recipe::train(&mut ctx, &[Part::One]).expect("stage 1");
    let s1 = summary_of(&ctx, Stage::Stage1).expect("stage 1 saved");
    assert_eq!(s1.steps, cfg.stage1.optim.steps);
    assert!(s1.val_loss.is_finite());

    let stage1_weights = read(ctx.run.checkpoint("stage1"));
    recipe::train(&mut ctx, &[Part::Two]).expect("stage 2");
    let s2 = summary_of(&ctx, Stage::Gaze { round: 1 }).expect("stage 2 saved");
    assert_eq!(s2.steps, cfg.stage2.optim.steps);
    // Stage II freezes the policy: its weights are bit-identical afterwards.
    assert_eq!(read(ctx.run.checkpoint("stage1")), stage1_weights);
    assert!(metric(&out, "stage2", "loss").iter().all(|v| v.is_finite()));

    recipe::train(&mut ctx, &[Part::Three]).expect("base and stage 3");
    let base = summary_of(&ctx, Stage::Base).expect("base saved");
    let s3 = summary_of(&ctx, Stage::Refine { round: 1 }).expect("stage 3 saved");
    let optim = &cfg.stage3.optim;
    assert_eq!(
        base.steps, s3.steps,
        "base and ActGaze take the same number of steps"
    );
    assert_eq!(metric(&out, "stage3", "align_loss").len(), optim.steps);
    assert_eq!(metric(&out, "stage3", "grad_cosine").len(), optim.steps);

    let seeds = actgaze_sim::eval_seeds(cfg.eval.seed_start, cfg.eval.episodes).expect("seeds");
    let (report, json) = actgaze_eval::report::evaluate_and_report(
        &out,
        "report",
        Condition::Clean,
        &seeds,
        &actgaze_eval::report::Methods::standard(&out),
        &ctx.device,
        "flex",
    )
    .expect("report");
    assert!(
        json.is_file() && out.join("report.md").is_file() && out.join("report-heatmaps").is_dir()
    );
    let s = &report.s_gt;
    for (key, v) in s.maps().into_iter().chain([("chance", Some(s.chance))]) {
        let v = v.unwrap_or_else(|| panic!("{key} missing"));
        assert!((0.0..=1.0).contains(&v), "{key} = {v}");
    }
    // The teacher's ceiling was measured after Stage II on the clean S_GT frames and is in the
    // report beside the three maps, with what the pretraining located.
    let teacher = report.teacher.as_ref().expect("teacher.json in the report");
    assert!(out.join("teacher.json").is_file());
    assert!(teacher.frames > 0 && teacher.frames <= cfg.eval.teacher_frames);
    for (key, v) in [
        ("teacher_dense", s.teacher_dense),
        ("teacher_sampled", s.teacher_sampled),
    ] {
        let v = v.unwrap_or_else(|| panic!("{key} missing"));
        assert!((0.0..=1.0).contains(&v), "{key} = {v}");
    }
    assert_eq!(teacher.dense_by_estimator.len(), 2);
    assert!((0.0..=1.0).contains(&teacher.sampled_holds_relevant));
    assert_eq!(report.pretrain_targets.as_deref(), Some("none"));
    let md = std::fs::read_to_string(out.join("report.md")).expect("md");
    assert!(md.contains("teacher, dense (ceiling)"), "{md}");
    // Stage II's and the policy stages' validation lines carry S_GT on held-out frames.
    assert!(!metric(&out, "stage2", "val_sgt").is_empty());
    assert!(!metric(&out, "stage3", "val_sgt").is_empty());
    let episodes = |s: &Option<actgaze_eval::report::Success>| s.as_ref().map(|s| s.episodes);
    assert_eq!(episodes(&report.success.base), Some(cfg.eval.episodes));
    assert_eq!(episodes(&report.success.actgaze), Some(cfg.eval.episodes));
    assert_eq!(report.steps["stage3"], cfg.stage3.optim.steps);
    // Every number of the report is recomputed from its saved records.
    let records: actgaze_eval::report::Records =
        actgaze_core::run::read_json(&out.join("report-records.json")).expect("records");
    let (s_gt, success, p) = actgaze_eval::report::recompute_from_records(&records);
    assert_eq!(s_gt, report.s_gt);
    assert_eq!(success, report.success);
    assert_eq!(p, report.p_values);
    std::fs::remove_dir_all(&root).ok();
}
