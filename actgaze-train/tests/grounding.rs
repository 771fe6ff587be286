//! The visual-grounding baselines (Table III): each trains its head phase on Stage I's frozen
//! policy, then its policy phase on the stage loop, and its grounding loss falls; the CoT network acts on its own predicted boxes while
//! training teacher-forces the labels; implicit grounding's decoder never touches the acting
//! path; detector labels are a fixed function of each frame, and oracle labels are the exact
//! object boxes.

use std::path::{Path, PathBuf};

use actgaze_core::config::{BoxLabels, GroundingKind};
use actgaze_core::detector::NormBox;
use actgaze_core::{ExperimentConfig, Stage};
use actgaze_policy::{FlowSample, PolicyNet};
use actgaze_train::grounding::{box_labels, box_targets};
use actgaze_train::recipe::ensure;
use actgaze_train::{RunInfo, TrainContext};
use actgaze_vision::to_vec;
use burn::tensor::Device;
use rand::SeedableRng;

static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("actgaze-grounding-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

fn smoke(data: &Path) -> ExperimentConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/smoke.toml");
    let mut cfg = ExperimentConfig::load(&path).expect("smoke preset");
    cfg.data.dir = data.to_path_buf();
    let o = &mut cfg.stage3.optim;
    o.steps = 40;
    o.batch_size = 4;
    o.shards = 2;
    o.lr = 3e-3;
    o.warmup_steps = 1;
    o.val_every = 20;
    o.checkpoint_every = 20;
    cfg
}

fn context(cfg: &ExperimentConfig, out: &Path) -> TrainContext {
    let info = RunInfo {
        git_commit: "test".into(),
        backend: "flex".into(),
        device: "cpu".into(),
        threads: 1,
    };
    TrainContext::prepare(cfg.clone(), out, Device::flex(), &info, false, false).expect("prepare")
}

fn grounding_losses(run: &Path, stage: &str) -> Vec<f64> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .expect("metrics")
        .lines()
        .filter_map(|l| actgaze_core::run::MetricLine::parse(l).ok())
        .filter(|m| m.stage == stage)
        .filter_map(|m| m.grounding_loss)
        .collect()
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

#[test]
fn each_baseline_trains_from_stage1_and_its_grounding_loss_falls() {
    let _guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = temp_dir("train");
    let cfg = smoke(&dir.join("data"));
    let mut ctx = context(&cfg, &dir.join("run"));
    ensure(&mut ctx, Stage::Stage1, false).expect("stage 1");
    let device = Device::flex();
    let batch_frames = ctx.data.val_subset(4);
    let batch = ctx.data.batch(&batch_frames, &device).expect("batch");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let flow = FlowSample::draw(batch.actions.clone(), &cfg.policy, &mut rng).expect("flow");
    for kind in [GroundingKind::Cot, GroundingKind::Implicit] {
        let stage = Stage::Grounding {
            kind,
            labels: BoxLabels::Oracle,
        };
        let s = ensure(&mut ctx, stage, false).expect("trains");
        assert_eq!(s.summary().steps, 40, "Stage III's steps");
        let losses = grounding_losses(ctx.run.root(), &stage.name());
        assert_eq!(losses.len(), 40);
        let (head, tail) = (mean(&losses[..5]), mean(&losses[35..]));
        assert!(
            tail < 0.9 * head,
            "{stage}: grounding loss {head} -> {tail}"
        );

        // The head phase left Stage I's policy as it was: without its grounding part the head
        // phase's network acts exactly as Stage I's.
        let stage1 = ctx.load_policy("stage1", &device).expect("stage 1 loads");
        let mut head: PolicyNet = ctx
            .load_policy(&stage.source(), &device)
            .expect("head phase");
        assert!(head.grounding.is_some());
        head.grounding = None;
        assert_eq!(
            to_vec(head.loss(&batch.obs, &flow).expect("acts").per_sample),
            to_vec(stage1.loss(&batch.obs, &flow).expect("acts").per_sample),
            "{stage}: the head phase froze the policy"
        );

        let net: PolicyNet = ctx.load_policy(&stage.output(), &device).expect("loads");
        let g = net
            .grounding
            .as_ref()
            .expect("the checkpoint keeps its grounding part");
        let out = net.loss(&batch.obs, &flow).expect("acts");
        match kind {
            GroundingKind::Cot => {
                assert!(g.cot.is_some() && g.recon.is_none());
                // The acting path conditions on the network's own boxes, training on the labels:
                // both run and differ.
                let set = box_labels(&ctx, BoxLabels::Oracle).expect("labels");
                let labels = box_targets(&set, &batch_frames, &device);
                let (forced, box_loss) =
                    actgaze_policy::cot_loss(&net, &batch.obs, &flow, &labels).expect("runs");
                assert!(to_vec(box_loss)[0].is_finite());
                let (a, b) = (to_vec(out.per_sample), to_vec(forced.per_sample));
                assert!(a.iter().zip(&b).any(|(x, y)| (x - y).abs() > 1e-7));
            }
            GroundingKind::Implicit => {
                assert!(g.recon.is_some() && g.cot.is_none());
                // The decoder is training-only: without it the network acts the same.
                let mut bare = net.clone();
                bare.grounding = None;
                let same = bare.loss(&batch.obs, &flow).expect("acts");
                assert_eq!(to_vec(out.per_sample), to_vec(same.per_sample));
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn detector_labels_are_a_fixed_function_of_each_frame_and_oracle_labels_are_exact() {
    let _guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = temp_dir("labels");
    let cfg = smoke(&dir.join("data"));
    let ctx = context(&cfg, &dir.join("run"));
    let side = ctx.data.dataset.image_side();
    let oracle = box_labels(&ctx, BoxLabels::Oracle).expect("oracle");
    let detector = box_labels(&ctx, BoxLabels::Detector).expect("detector");
    let again = box_labels(&ctx, BoxLabels::Detector).expect("detector");
    assert_eq!(detector.labels, again.labels, "deterministic");
    let (mut visible, mut missed, mut moved) = (0, 0, 0);
    for (e, ep) in ctx.data.dataset.episodes.iter().enumerate() {
        for (t, frame) in ep.object_boxes.iter().enumerate() {
            for (v, objects) in frame.iter().enumerate() {
                for (o, exact) in objects.iter().enumerate() {
                    let want = exact.map(|b| {
                        let n = NormBox::from_pixels(&b, side);
                        [n.cx, n.cy, n.w, n.h]
                    });
                    assert_eq!(oracle.labels[e][t][v][o], want);
                    if exact.is_some() {
                        visible += 1;
                        match detector.labels[e][t][v][o] {
                            None => missed += 1,
                            Some(d) if Some(d) != want => moved += 1,
                            Some(_) => {}
                        }
                    } else {
                        assert_eq!(detector.labels[e][t][v][o], None, "no detection of nothing");
                    }
                }
            }
        }
    }
    assert!(visible > 100, "{visible} visible boxes");
    let miss = missed as f64 / visible as f64;
    assert!(miss > 0.03 && miss < 0.4, "miss rate {miss}");
    assert!(
        moved as f64 > 0.5 * visible as f64,
        "{moved} of {visible} jittered"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Rewrites the dataset in `dir` as format 1: the object tensors gone from every shard and the
/// manifest's version, shapes and shard checksums to match.
fn downgrade_to_format_1(dir: &Path) {
    use safetensors::SafeTensors;
    use safetensors::tensor::TensorView;
    let path = dir.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).expect("manifest")).expect("json");
    let shards = m["shards"].as_array().expect("shards").len();
    for i in 0..shards {
        let file = m["shards"][i]["file"].as_str().expect("file").to_string();
        let bytes = std::fs::read(dir.join(&file)).expect("shard");
        let st = SafeTensors::deserialize(&bytes).expect("safetensors");
        let kept: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = st
            .tensors()
            .into_iter()
            .filter(|(n, _)| !n.ends_with(".object_visible") && !n.ends_with(".object_boxes"))
            .map(|(n, t)| (n, t.dtype(), t.shape().to_vec(), t.data().to_vec()))
            .collect();
        let views: Vec<(String, TensorView<'_>)> = kept
            .iter()
            .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).expect("view")))
            .collect();
        let out = safetensors::serialize(views, None).expect("serialize");
        std::fs::write(dir.join(&file), &out).expect("write shard");
        m["shards"][i]["bytes"] = serde_json::json!(out.len());
        m["shards"][i]["sha256"] = serde_json::json!(actgaze_core::run::sha256_hex(&out));
    }
    m["format_version"] = serde_json::json!(1);
    for k in ["object_visible", "object_boxes"] {
        m["shapes"].as_object_mut().expect("shapes").remove(k);
    }
    std::fs::write(&path, m.to_string()).expect("write manifest");
}

#[test]
fn a_format_1_cache_is_refused_with_its_manifest_named_and_left_as_it_was() {
    let _guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = temp_dir("format1");
    let cfg = smoke(&dir.join("data"));
    let cache = actgaze_train::data::dataset_dir(&cfg, cfg.task);
    actgaze_train::data::ensure_dataset(&cfg, cfg.task, &cache).expect("generates");
    downgrade_to_format_1(&cache);
    let manifest = cache.join("manifest.json");
    let before = std::fs::read(&manifest).expect("manifest");
    let err = actgaze_train::data::ensure_dataset(&cfg, cfg.task, &cache)
        .expect_err("a format-1 cache is no longer read");
    assert!(
        matches!(
            &err,
            actgaze_train::TrainError::Sim(actgaze_sim::SimError::FormatVersion {
                path,
                found: 1,
                expected: 2,
            }) if path == &manifest
        ),
        "{err}"
    );
    let text = err.to_string();
    for part in [
        manifest.display().to_string().as_str(),
        "`format_version`",
        "older version",
        "must be regenerated",
        "delete the directory",
    ] {
        assert!(text.contains(part), "`{part}` missing from: {text}");
    }
    assert_eq!(
        std::fs::read(&manifest).expect("manifest"),
        before,
        "not upgraded in place"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
