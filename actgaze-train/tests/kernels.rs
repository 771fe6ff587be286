//! The fused CPU kernels (`kernels = "fused"`, the default) train Stage I as the decomposed burn
//! ops do: 50 steps from the same initialization give the same losses within 1e-5 (relative),
//! and not bit for bit, which shows that the config's choice reached every network the run built.

use std::path::{Path, PathBuf};

use actgaze_core::ExperimentConfig;
use actgaze_core::Stage;
use actgaze_core::config::Kernels;
use actgaze_train::policy_stage::{PolicyInit, PolicyMethod};
use actgaze_train::stage_loop;
use actgaze_train::{RunInfo, TrainContext};
use burn::tensor::Device;

const STEPS: usize = 50;

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("actgaze-kernels-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

/// Stage I's per-step training losses and final validation loss with `kernels`.
fn stage1(data: &Path, out: &Path, kernels: Kernels) -> (Vec<f64>, f32) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/smoke.toml");
    let mut cfg = ExperimentConfig::load(&path).expect("smoke preset");
    cfg.kernels = kernels;
    cfg.data.dir = data.to_path_buf();
    cfg.pretrain.optim.steps = 0;
    // A model with the quick preset's head width (16) and several heads, so that attention,
    // LayerNorm and GELU all run at realistic row lengths.
    cfg.vision.d_model = 32;
    cfg.vision.heads = 2;
    cfg.policy.expert_d_model = 32;
    cfg.policy.expert_heads = 2;
    let o = &mut cfg.stage1.optim;
    o.steps = STEPS;
    o.batch_size = 4;
    o.warmup_steps = 5;
    o.val_every = STEPS;
    o.checkpoint_every = STEPS;
    let info = RunInfo {
        git_commit: "test".into(),
        backend: "flex".into(),
        device: "cpu".into(),
        threads: 1,
    };
    let mut ctx = TrainContext::prepare(cfg.clone(), out, Device::flex(), &info, false, false)
        .expect("prepare");
    let mut stage1 = PolicyMethod::new(
        &ctx,
        Stage::Stage1,
        cfg.stage1.optim.clone(),
        PolicyInit::Scratch,
        None,
        None,
    );
    let summary = stage_loop::run(&mut ctx, &mut stage1).expect("stage 1");
    let metrics = std::fs::read_to_string(out.join("metrics.jsonl")).expect("metrics");
    let losses = metrics
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["stage"] == "stage1")
        .filter_map(|v| v["loss"].as_f64())
        .collect();
    (losses, summary.val_loss)
}

#[test]
fn fused_kernels_train_stage1_as_the_decomposed_ops_do() {
    let dir = temp_dir("stage1");
    let data = dir.join("data");
    let (fused, val_fused) = stage1(&data, &dir.join("fused"), Kernels::Fused);
    let (reference, val_ref) = stage1(&data, &dir.join("decomposed"), Kernels::Decomposed);
    assert_eq!(fused.len(), STEPS);
    assert_eq!(reference.len(), STEPS);
    // The first step sees the same weights: only rounding differs.
    assert!(
        (fused[0] - reference[0]).abs() <= 1e-5 * reference[0].abs(),
        "step 1: {} vs {}",
        fused[0],
        reference[0]
    );
    // Rounding differences compound through 50 Adam steps; measured 1.7e-7 at most (relative),
    // the bound leaves a factor of 50.
    let worst = fused
        .iter()
        .zip(&reference)
        .map(|(a, b)| (a - b).abs() / b.abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-5, "largest relative loss difference {worst:e}");
    // The two runs took different ops: equal losses at every step would mean the decomposed
    // run's networks ignored `kernels`.
    assert!(
        worst > 0.0,
        "the decomposed run trained on the fused kernels"
    );
    assert!(
        ((val_fused - val_ref) / val_ref).abs() < 1e-5,
        "validation {val_fused} vs {val_ref}"
    );
    eprintln!("largest relative loss difference over {STEPS} steps: {worst:e}");
    let _ = std::fs::remove_dir_all(&dir);
}
