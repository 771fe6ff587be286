//! Run directories and `--resume`: an interrupted run resumes to the weights of an uninterrupted
//! one; corrupt resume state and mismatched configs are refused.

mod common;

use std::path::{Path, PathBuf};

use actgaze_train::stage_loop;
use actgaze_train::{TrainContext, TrainError};
use burn::tensor::Device;
use common::{context, info, serial, smoke, stage1, temp_dir};

fn read(path: PathBuf) -> Vec<u8> {
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Every tensor of a safetensors file: name, shape and raw bytes, sorted by name.
fn tensors(path: &Path) -> Vec<(String, Vec<usize>, Vec<u8>)> {
    let bytes = read(path.to_path_buf());
    let file = safetensors::SafeTensors::deserialize(&bytes).expect("valid safetensors");
    let mut out: Vec<_> = file
        .tensors()
        .into_iter()
        .map(|(name, view)| (name, view.shape().to_vec(), view.data().to_vec()))
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

fn metric(run: &Path, stage: &str, key: &str) -> Vec<f64> {
    actgaze_train::metrics::read_stage(&run.join("metrics.jsonl"), stage)
        .expect("metrics")
        .iter()
        .filter_map(|m| {
            m.values()
                .into_iter()
                .find(|(k, _)| k == key)
                .map(|(_, v)| v)
        })
        .collect()
}

#[test]
fn resume_reaches_the_weights_of_an_uninterrupted_run() {
    let _serial = serial();
    let root = temp_dir("resume");
    let cfg = smoke(&root.join("data"));
    let whole = root.join("whole");
    let mut ctx = context(&cfg, &whole, false);
    stage1(&mut ctx).expect("uninterrupted");

    let split = root.join("split");
    let mut ctx = context(&cfg, &split, false);
    ctx.interrupt_after = Some(cfg.stage1.optim.checkpoint_every);
    match stage1(&mut ctx) {
        Err(TrainError::Interrupted { step, .. }) => {
            assert_eq!(step, cfg.stage1.optim.checkpoint_every)
        }
        other => panic!("expected an interruption, got {other:?}"),
    }
    assert!(!split.join("stage1.safetensors").exists());
    let mut ctx = context(&cfg, &split, true);
    let resumed = stage1(&mut ctx).expect("resumed");
    assert_eq!(resumed.steps, cfg.stage1.optim.steps);
    // Tensor by tensor (the file's JSON header orders its metadata arbitrarily).
    assert!(
        tensors(&split.join("stage1.safetensors")) == tensors(&whole.join("stage1.safetensors")),
        "resumed weights differ from the uninterrupted run's"
    );
    // Each step is logged once.
    assert_eq!(
        metric(&split, "stage1", "loss"),
        metric(&whole, "stage1", "loss")
    );
    // The finished stage leaves no resume slots behind.
    assert!(
        !split.join("stage1.resume-a.json").exists()
            && !split.join("stage1.resume-b.json").exists()
    );
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn a_run_directory_with_another_config_is_refused() {
    let _serial = serial();
    let root = temp_dir("refuse");
    let cfg = smoke(&root.join("data"));
    let out = root.join("run");
    drop(context(&cfg, &out, false));
    let mut other = cfg.clone();
    other.seed = 99;
    let err = TrainContext::prepare(other, &out, Device::flex(), &info(), false, false)
        .err()
        .expect("different config");
    assert!(err.to_string().contains("different config.toml"), "{err}");
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn a_corrupt_resume_slot_is_rejected_with_its_file_named() {
    let _serial = serial();
    let root = temp_dir("corrupt");
    let cfg = smoke(&root.join("data"));
    let out = root.join("run");
    let mut ctx = context(&cfg, &out, false);
    ctx.interrupt_after = Some(cfg.stage1.optim.checkpoint_every);
    assert!(stage1(&mut ctx).is_err());
    let optim = out.join("stage1.resume-a.optim");
    let mut bytes = read(optim.clone());
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&optim, bytes).expect("write");
    let mut ctx = context(&cfg, &out, true);
    let err = stage1(&mut ctx).expect_err("corrupt optimizer state");
    assert!(err.to_string().contains("stage1.resume-a.optim"), "{err}");
    std::fs::remove_dir_all(&root).ok();
}

/// The joint ablation trains for the steps Stage I took (here stopped early by `eps_act`), plus
/// Stage III's, not for Stage I's cap; an interrupted joint run resumes to the same weights.
#[test]
fn the_joint_budget_is_the_steps_stage1_took_and_survives_a_resume() {
    use actgaze_core::Stage;
    use actgaze_train::recipe;
    let _serial = serial();
    let root = temp_dir("joint");
    let mut cfg = smoke(&root.join("data"));
    // Every validation loss is below this: Stage I stops at its first validation.
    cfg.stage1.eps_act = 1e6;
    let first_val = cfg.stage1.optim.val_every;
    assert!(first_val < cfg.stage1.optim.steps, "the cap is not reached");
    let budget = first_val + cfg.stage3.optim.steps;

    // A run without Stage I trains it first, then the joint ablation for its steps.
    let whole = root.join("whole");
    let mut ctx = context(&cfg, &whole, false);
    let joint = recipe::ensure(&mut ctx, Stage::Joint, true).expect("joint");
    assert_eq!(joint.summary().steps, budget);
    let stage1 = stage_loop::summary_of(&ctx, Stage::Stage1).expect("stage1 saved");
    assert_eq!(stage1.steps, first_val);
    assert_eq!(
        metric(&whole, "joint", "loss").len(),
        budget,
        "one line per joint step"
    );

    // A run that holds Stage I's checkpoint (the reproduction copies the main run's) reads
    // the count from it; interrupted after a checkpoint, it resumes to the same weights.
    let split = root.join("split");
    let mut ctx = context(&cfg, &split, false);
    recipe::ensure(&mut ctx, Stage::Stage1, true).expect("stage1");
    ctx.interrupt_after = Some(cfg.stage1.optim.checkpoint_every);
    match recipe::ensure(&mut ctx, Stage::Joint, true) {
        Err(TrainError::Interrupted { stage, step }) => {
            assert_eq!(
                (stage.as_str(), step),
                ("joint", cfg.stage1.optim.checkpoint_every)
            )
        }
        other => panic!("expected an interruption, got {other:?}"),
    }
    let mut ctx = context(&cfg, &split, true);
    let resumed = recipe::ensure(&mut ctx, Stage::Joint, true).expect("resumed");
    assert_eq!(resumed.summary().steps, budget);
    for name in ["joint.safetensors", "joint-gaze.safetensors"] {
        assert!(
            tensors(&split.join(name)) == tensors(&whole.join(name)),
            "{name}: the resumed joint run differs from the uninterrupted one"
        );
    }
    std::fs::remove_dir_all(&root).ok();
}
