//! Faults leave nothing behind: a NaN or an infinity in a batch stops the stage with
//! [`TrainError::NonFinite`] naming the stage, the step and the frames, and the last good
//! checkpoint (the resume slot written before the fault) is untouched.

use std::path::{Path, PathBuf};

use actgaze_core::ExperimentConfig;
use actgaze_sim::Rows;
use actgaze_train::policy_stage::{PolicyInit, PolicyMethod};
use actgaze_train::stage_loop::{self, StageSummary};
use actgaze_train::{RunInfo, TrainContext, TrainError};
use burn::tensor::Device;

/// burn's device seed is process-global on the CPU backend: tests that seed and initialize models
/// run one at a time so that each sees its own seeded stream.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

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

fn context(cfg: &ExperimentConfig, out: &Path, resume: bool) -> TrainContext {
    let info = RunInfo {
        git_commit: "test".into(),
        backend: "flex".into(),
        device: "cpu".into(),
        threads: 1,
    };
    TrainContext::prepare(cfg.clone(), out, Device::flex(), &info, resume, false).expect("prepare")
}

fn stage1(ctx: &mut TrainContext) -> Result<StageSummary, TrainError> {
    let mut method = PolicyMethod::stage1(ctx, PolicyInit::Scratch);
    stage_loop::run(ctx, &mut method)
}

/// Every file of `dir` with its bytes, sorted by name.
fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<_> = std::fs::read_dir(dir)
        .expect("list")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.is_file())
        .map(|p| {
            let name = p.file_name().expect("name").to_string_lossy().into_owned();
            (name, std::fs::read(&p).expect("read"))
        })
        .collect();
    out.sort();
    out
}

/// Replaces every recorded action of the run's demonstrations with `value`.
fn poison_actions(ctx: &mut TrainContext, value: f32) {
    for ep in &mut ctx.data.dataset.episodes {
        let width = ep.actions.width();
        let n = ep.actions.as_flat().len();
        ep.actions = Rows::from_flat(width, vec![value; n]).expect("same shape");
    }
}

#[test]
fn a_nan_or_an_infinity_in_a_batch_stops_stage1_and_keeps_the_last_checkpoint() {
    let _serial = serial();
    let root = temp_dir("faults");
    let cfg = smoke(&root.join("data"));
    let out = root.join("run");
    let every = cfg.stage1.optim.checkpoint_every;
    let mut ctx = context(&cfg, &out, false);
    ctx.interrupt_after = Some(every);
    assert!(matches!(stage1(&mut ctx), Err(TrainError::Interrupted { step, .. }) if step == every));
    drop(ctx);
    let before = files(&out);
    assert!(
        before
            .iter()
            .any(|(n, _)| n == "stage1.resume-a.safetensors"),
        "the good checkpoint: {:?}",
        before.iter().map(|(n, _)| n).collect::<Vec<_>>()
    );

    for value in [f32::NAN, f32::INFINITY] {
        let mut ctx = context(&cfg, &out, true);
        poison_actions(&mut ctx, value);
        match stage1(&mut ctx) {
            Err(TrainError::NonFinite {
                what,
                value: v,
                stage,
                step,
                frames,
            }) => {
                assert_eq!(stage, "stage1");
                assert_eq!(step, every, "the first step after the checkpoint");
                assert_eq!(what, "action loss");
                assert!(!v.is_finite());
                assert!(!frames.is_empty());
            }
            other => panic!("expected NonFinite for {value}, got {other:?}"),
        }
        drop(ctx);
        let after = files(&out);
        let checkpoints = |f: &[(String, Vec<u8>)]| -> Vec<(String, Vec<u8>)> {
            f.iter()
                .filter(|(n, _)| n.ends_with(".safetensors") || n.contains(".resume-"))
                .cloned()
                .collect()
        };
        assert!(
            checkpoints(&after) == checkpoints(&before),
            "the checkpoints changed after a {value} in the batch"
        );
        assert!(
            !after.iter().any(|(n, _)| n.ends_with(".tmp")),
            "no temporary file is left"
        );
        assert!(!out.join("stage1.safetensors").exists());
    }
    std::fs::remove_dir_all(&root).ok();
}
