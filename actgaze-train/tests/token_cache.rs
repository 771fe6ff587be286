//! With `stage1.freeze_vision`, Stage I takes the frozen ViT's tokens from a per-frame cache
//! (`stage1.vision_cache_mib`) instead of encoding every batch's images: the losses are those
//! of the uncached stage within rounding, the ViT's weights do not move, and a budget too
//! small for the dataset turns the cache off.

use std::path::{Path, PathBuf};

use actgaze_core::ExperimentConfig;
use actgaze_core::Stage;
use actgaze_train::policy_stage::{PolicyInit, PolicyMethod};
use actgaze_train::stage_loop;
use actgaze_train::{RunInfo, TrainContext};
use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};

const STEPS: usize = 30;

fn temp_dir(name: &str) -> PathBuf {
    let dir =
        std::env::temp_dir().join(format!("actgaze-token-cache-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

struct Run {
    losses: Vec<f64>,
    val_loss: f32,
    cached: Option<usize>,
    /// The ViT's weights before and after Stage I.
    vit: (Vec<f32>, Vec<f32>),
}

/// Every float parameter of a module, in visiting order.
struct Values(Vec<f32>);

impl ModuleVisitor for Values {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let v = param.val().into_data().try_into_vec::<f32>().expect("f32");
        self.0.extend(v);
    }
}

fn vit_weights(ctx: &TrainContext, name: &str) -> Vec<f32> {
    let net = ctx.load_policy(name, &ctx.device).expect("checkpoint");
    let mut values = Values(Vec::new());
    net.prefix.vit.visit(&mut values);
    values.0
}

/// Stage I, from the pretrained network, with a cache budget of `mib` (0: none).
fn stage1(data: &Path, out: &Path, mib: usize) -> Run {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/smoke.toml");
    let mut cfg = ExperimentConfig::load(&path).expect("smoke preset");
    cfg.data.dir = data.to_path_buf();
    cfg.stage1.freeze_vision = true;
    cfg.stage1.vision_cache_mib = mib;
    let o = &mut cfg.stage1.optim;
    o.steps = STEPS;
    o.batch_size = 4;
    o.warmup_steps = 5;
    o.val_every = 10;
    o.checkpoint_every = STEPS;
    // Two micro-batches, so that both inputs are sliced (`StepInput::part`).
    o.shards = 2;
    let info = RunInfo {
        git_commit: "test".into(),
        backend: "flex".into(),
        device: "cpu".into(),
        threads: 1,
    };
    let mut ctx = TrainContext::prepare(cfg.clone(), out, Device::flex(), &info, false, false)
        .expect("prepare");
    actgaze_train::recipe::ensure(&mut ctx, Stage::Pretrain, false).expect("pretraining");
    let mut stage1 = PolicyMethod::stage1(&ctx, PolicyInit::From(Stage::Pretrain.output()));
    let summary = stage_loop::run(&mut ctx, &mut stage1).expect("stage 1");
    let metrics = std::fs::read_to_string(out.join("metrics.jsonl")).expect("metrics");
    let losses = metrics
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v["stage"] == "stage1")
        .filter_map(|v| v["loss"].as_f64())
        .collect();
    Run {
        losses,
        val_loss: summary.val_loss,
        cached: stage1.cached_frames(),
        vit: (
            vit_weights(&ctx, &Stage::Pretrain.output()),
            vit_weights(&ctx, &Stage::Stage1.output()),
        ),
    }
}

#[test]
fn a_cached_frozen_vit_trains_stage1_as_encoding_every_batch_does() {
    let dir = temp_dir("stage1");
    let data = dir.join("data");
    let cached = stage1(&data, &dir.join("cached"), 4096);
    let plain = stage1(&data, &dir.join("plain"), 0);
    assert_eq!(plain.cached, None, "budget 0: no cache");
    let frames = cached.cached.expect("the cache is on");
    // 30 steps of 4 frames plus the validation frames, some drawn twice.
    assert!(
        frames > 0 && frames <= STEPS * 4 + 128,
        "{frames} frames cached"
    );
    assert_eq!(cached.losses.len(), STEPS);
    assert_eq!(plain.losses.len(), STEPS);
    // The same weights and batches: only the rounding of a frame's tokens may differ (the ViT
    // runs on the inference device, on other batch compositions). Measured 1.4e-7 at most
    // (relative) with the batch in one piece and 0 in two micro-batches; the bound leaves a
    // factor of 70.
    let worst = cached
        .losses
        .iter()
        .zip(&plain.losses)
        .map(|(a, b)| (a - b).abs() / b.abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-5, "largest relative loss difference {worst:e}");
    assert!(
        ((cached.val_loss - plain.val_loss) / plain.val_loss).abs() < 1e-5,
        "validation {} vs {}",
        cached.val_loss,
        plain.val_loss
    );
    // Frozen means frozen: the cache is only right because the ViT does not move.
    for run in [&cached, &plain] {
        assert!(!run.vit.0.is_empty());
        assert_eq!(run.vit.0, run.vit.1, "the ViT moved in Stage I");
    }
    eprintln!("largest relative loss difference over {STEPS} steps: {worst:e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_budget_below_the_dataset_turns_the_cache_off() {
    let dir = temp_dir("budget");
    let run = stage1(&dir.join("data"), &dir.join("run"), 1);
    assert_eq!(
        run.cached, None,
        "1 MiB cannot hold the smoke dataset's tokens"
    );
    assert_eq!(run.losses.len(), STEPS);
    let _ = std::fs::remove_dir_all(&dir);
}
