//! Faults leave nothing behind:
//! - a NaN or an infinity in a batch stops Stage I, Stage II or Stage III with
//!   [`TrainError::NonFinite`] naming the stage, the step and the frames, and the last good
//!   checkpoint (the resume slot written before the fault) is untouched;
//! - a disk that fills up in the middle of a checkpoint stops the run naming the file and the
//!   cause once, leaves no temporary file, and `--resume` on the freed disk finishes with the
//!   tensors of a run that was never disturbed.

mod common;

use std::path::Path;

use actgaze_core::run::faults;
use actgaze_core::{ExperimentConfig, Stage};
use actgaze_sim::Rows;
use actgaze_train::recipe::{self, Part};
use actgaze_train::{TrainContext, TrainError};
use common::{context, serial, smoke, stage1, temp_dir};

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

/// The checkpoints and resume slots of `files`.
fn checkpoints(files: &[(String, Vec<u8>)]) -> Vec<(String, Vec<u8>)> {
    files
        .iter()
        .filter(|(n, _)| n.ends_with(".safetensors") || n.contains(".resume-"))
        .cloned()
        .collect()
}

/// Interrupts `stage` after its first checkpoint, then resumes it twice with a NaN and with an
/// infinity in every batch: each stops with `NonFinite` naming the stage and `what`, at the
/// first step after the checkpoint, and leaves the run directory's checkpoints as they were.
fn poisoned_resumes_stop(cfg: &ExperimentConfig, out: &Path, stage: Stage, what: &str) {
    let every = match stage {
        Stage::Gaze { .. } => cfg.stage2.optim.checkpoint_every,
        _ => cfg.stage3.optim.checkpoint_every,
    };
    let mut ctx = context(cfg, out, true);
    ctx.interrupt_after = Some(every);
    let first = recipe::ensure(&mut ctx, stage, false);
    assert!(
        matches!(first, Err(TrainError::Interrupted { step, .. }) if step == every),
        "{stage}: {first:?}"
    );
    drop(ctx);
    let before = files(out);
    for value in [f32::NAN, f32::INFINITY] {
        let mut ctx = context(cfg, out, true);
        poison_actions(&mut ctx, value);
        match recipe::ensure(&mut ctx, stage, false) {
            Err(TrainError::NonFinite {
                what: w,
                stage: s,
                step,
                frames,
                ..
            }) => {
                assert_eq!(s, stage.name());
                assert_eq!(w, what, "{stage}");
                assert_eq!(step, every, "{stage}: the first step after the checkpoint");
                assert!(!frames.is_empty());
            }
            other => panic!("{stage}: expected NonFinite for {value}, got {other:?}"),
        }
        drop(ctx);
        let after = files(out);
        assert!(
            checkpoints(&after) == checkpoints(&before),
            "{stage}: the checkpoints changed after a {value} in the batch"
        );
        assert!(!after.iter().any(|(n, _)| n.ends_with(".tmp")), "{stage}");
        assert!(!out.join(format!("{}.safetensors", stage.output())).exists());
    }
}

#[test]
fn a_nan_or_an_infinity_in_a_batch_stops_stage2_and_stage3_and_keeps_the_last_checkpoint() {
    let _serial = serial();
    let root = temp_dir("faults-23");
    let cfg = smoke(&root.join("data"));
    let out = root.join("run");
    let mut ctx = context(&cfg, &out, false);
    recipe::train(&mut ctx, &[Part::One]).expect("Stage I");
    drop(ctx);

    poisoned_resumes_stop(&cfg, &out, Stage::Gaze { round: 1 }, "clean action loss");
    // Stage II finished on clean data, then Stage III is poisoned the same way.
    let mut ctx = context(&cfg, &out, true);
    recipe::ensure(&mut ctx, Stage::Gaze { round: 1 }, false).expect("Stage II");
    drop(ctx);
    poisoned_resumes_stop(&cfg, &out, Stage::Refine { round: 1 }, "action loss");
    std::fs::remove_dir_all(&root).ok();
}

#[test]
fn a_full_disk_mid_checkpoint_then_resume_gives_the_undisturbed_tensors() {
    let _serial = serial();
    let root = temp_dir("faults-disk");
    let cfg = smoke(&root.join("data"));
    let every = cfg.stage1.optim.checkpoint_every;
    assert!(
        every < cfg.stage1.optim.steps,
        "a checkpoint before the last one"
    );

    // The undisturbed run.
    let undisturbed = root.join("undisturbed");
    let mut ctx = context(&cfg, &undisturbed, false);
    stage1(&mut ctx).expect("undisturbed Stage I");
    drop(ctx);
    let want = std::fs::read(undisturbed.join("stage1.safetensors")).expect("stage1 weights");

    // The same run, its disk full half way through the final checkpoint's weights.
    let out = root.join("run");
    let mut ctx = context(&cfg, &out, false);
    ctx.interrupt_after = Some(every);
    assert!(matches!(
        stage1(&mut ctx),
        Err(TrainError::Interrupted { .. })
    ));
    drop(ctx);
    let slot = checkpoints(&files(&out));
    let mut ctx = context(&cfg, &out, true);
    faults::disk_full_after(want.len() as u64 / 2);
    let full = stage1(&mut ctx);
    faults::disk_freed();
    drop(ctx);
    let message = match full {
        Err(e) => e.to_string(),
        Ok(s) => panic!("the full disk went unnoticed: {s:?}"),
    };
    let cause = std::io::Error::from_raw_os_error(28).to_string();
    assert!(message.contains(&cause), "{message}");
    assert_eq!(
        message.matches(&cause).count(),
        1,
        "the cause once: {message}"
    );
    assert!(
        message.contains(".tmp") || message.contains("stage1"),
        "{message}"
    );
    let after = files(&out);
    assert!(
        !after.iter().any(|(n, _)| n.ends_with(".tmp")),
        "a temporary file is left: {:?}",
        after.iter().map(|(n, _)| n).collect::<Vec<_>>()
    );
    assert!(
        checkpoints(&after) == slot,
        "the last good checkpoint changed"
    );

    // The disk freed, --resume finishes from the slot with the undisturbed run's tensors.
    let mut ctx = context(&cfg, &out, true);
    stage1(&mut ctx).expect("resumed Stage I");
    drop(ctx);
    let got = std::fs::read(out.join("stage1.safetensors")).expect("stage1 weights");
    assert!(
        got == want,
        "the resumed run's tensors differ from the undisturbed run's"
    );
    assert!(!files(&out).iter().any(|(n, _)| n.ends_with(".tmp")));
    std::fs::remove_dir_all(&root).ok();
}
