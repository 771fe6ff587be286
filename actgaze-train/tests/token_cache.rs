//! With `stage1.freeze_vision`, Stage I takes the frozen ViT's tokens from a per-frame cache
//! (`stage1.vision_cache_mib`) instead of encoding every batch's images: the losses are those
//! of the uncached stage within rounding, the ViT's weights do not move, and a budget too
//! small for the dataset turns the cache off. The later stages of the run read the same cache,
//! and Stage II's relevance from cached clean tokens is the relevance from encoded ones.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use actgaze_core::ExperimentConfig;
use actgaze_core::Stage;
use actgaze_train::policy_stage::{PolicyInit, PolicyMethod};
use actgaze_train::relevance::Relevance;
use actgaze_train::stage_loop;
use actgaze_train::stage2::{intervention_spec, relevance_batch};
use actgaze_train::token_cache::{SharedTokenCache, TokenCache, lock};
use actgaze_train::{RunInfo, TrainContext};
use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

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

/// A smoke-preset run with the ViT frozen and a cache budget of `mib` (0: none), pretrained.
fn pretrained(data: &Path, out: &Path, mib: usize) -> TrainContext {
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
    let mut ctx =
        TrainContext::prepare(cfg, out, Device::flex(), &info, false, false).expect("prepare");
    actgaze_train::recipe::ensure(&mut ctx, Stage::Pretrain, false).expect("pretraining");
    ctx
}

/// Stage I, from the pretrained network, with a cache budget of `mib` (0: none).
fn stage1(data: &Path, out: &Path, mib: usize) -> Run {
    let mut ctx = pretrained(data, out, mib);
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

#[test]
fn the_later_stages_read_stage1s_cache_and_another_vit_gets_a_fresh_one() {
    let dir = temp_dir("shared");
    let mut ctx = pretrained(&dir.join("data"), &dir.join("run"), 4096);
    let mut stage1 = PolicyMethod::stage1(&ctx, PolicyInit::From(Stage::Pretrain.output()));
    stage_loop::run(&mut ctx, &mut stage1).expect("stage 1");
    let cache = ctx
        .vision_tokens
        .clone()
        .expect("Stage I made the run's cache");
    let after_stage1 = lock(&cache).len();
    assert!(after_stage1 > 0);

    // The base continuation starts from Stage I's policy, whose ViT is the same: same cache.
    let mut base = PolicyMethod::base(&ctx);
    stage_loop::run(&mut ctx, &mut base).expect("base");
    assert!(Arc::ptr_eq(
        &cache,
        ctx.vision_tokens.as_ref().expect("cache")
    ));
    assert!(base.cached_frames().expect("base cached") >= after_stage1);

    // Stage II's relevance from the cached clean tokens is the relevance from encoding them.
    let policy = ctx.load_policy("stage1", &ctx.device).expect("stage1");
    let shared = TokenCache::shared(&mut ctx, &policy, false).expect("cache on");
    assert!(
        Arc::ptr_eq(&cache, &shared),
        "Stage I's policy has the same ViT"
    );
    let spec = intervention_spec(&ctx).expect("spec");
    let frames = ctx.data.val_subset(6);
    let relevance = |cache: Option<&SharedTokenCache>| {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        relevance_batch(&ctx, &policy, &spec, &frames, cache, &mut rng)
            .expect("relevance")
            .relevance
    };
    let (encoded, cached) = (relevance(None), relevance(Some(&shared)));
    let flat = |r: &Relevance| -> Vec<f32> {
        let mut v = r.clean_loss.clone();
        v.extend(r.r_view.iter().flatten());
        v.extend(r.r_block.iter().flatten().flatten());
        v
    };
    assert_eq!(encoded.sampled, cached.sampled, "the same candidates");
    let (a, b) = (flat(&encoded), flat(&cached));
    let scale = a.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let worst = a
        .iter()
        .zip(&b)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
    // A frame's tokens do not depend on its batch: measured 0 here (the same bits).
    assert!(
        worst <= 1e-6 * scale,
        "largest difference {worst:e} against {scale:e}"
    );
    eprintln!("largest relevance difference, cached against encoded: {worst:e}");

    // Another ViT (fresh weights of another seed) must not read these tokens.
    let other = actgaze_vision::init_seeded(&ctx.device, 99, |d| ctx.policy_config().init(d))
        .expect("init");
    assert!(!lock(&cache).made_by(&other));
    let fresh = TokenCache::shared(&mut ctx, &other, false).expect("cache on");
    assert!(!Arc::ptr_eq(&cache, &fresh));
    assert!(lock(&fresh).is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}
