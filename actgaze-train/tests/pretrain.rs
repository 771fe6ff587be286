//! Perception pretraining (`[pretrain]`): the targets replay each demonstration exactly, the
//! pose loss falls, the pretrained network is saved as a policy checkpoint of the run and is
//! where Stage I starts, and a run directory that already holds it reuses it.

use std::path::{Path, PathBuf};

use actgaze_core::config::{PretrainTargets, SceneConfig};
use actgaze_core::{Condition, ExperimentConfig, TaskName};
use actgaze_sim::tasks::YawSymmetry;
use actgaze_sim::{Episode, Expert};
use actgaze_train::data::dataset_dir;
use actgaze_train::policy_stage::PolicyInit;
use actgaze_train::pretrain::{
    PRETRAINED, demo_targets, keypoint_targets, object_keypoints, pose_targets, stage1_init,
};
use actgaze_train::{RunInfo, TrainContext};
use burn::tensor::Device;

static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("actgaze-pretrain-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

fn smoke(data: &Path, steps: usize) -> ExperimentConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/smoke.toml");
    let mut cfg = ExperimentConfig::load(&path).expect("smoke preset");
    cfg.data.dir = data.to_path_buf();
    cfg.pretrain.optim.steps = steps;
    cfg.pretrain.optim.batch_size = 4;
    cfg.pretrain.optim.warmup_steps = 1;
    cfg.pretrain.optim.val_every = steps;
    cfg.pretrain.optim.checkpoint_every = steps;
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

#[test]
fn targets_replay_every_demonstration_and_say_where_things_are_from_the_gripper() {
    let dir = temp_dir("targets");
    let cfg = smoke(&dir.join("data"), 2);
    let ctx = context(&cfg, &dir.join("run"));
    let data = &ctx.data.dataset;
    let parts = PretrainTargets::TaskParts;
    let rows = demo_targets(data, &dataset_dir(&cfg, cfg.task), parts).expect("replays");
    assert_eq!(rows.len(), data.episodes.len());
    for (r, e) in rows.iter().zip(&data.episodes) {
        assert_eq!(r.len(), e.len());
    }
    // Step 3 of the first demonstration, by hand.
    let rec = &data.episodes[0];
    let mut ep = Episode::new(data.task, Condition::Clean, rec.seed, &data.sim);
    let mut expert = Expert::new(rec.seed, &data.sim);
    for _ in 0..3 {
        let a = expert.act(&ep);
        ep.step(&a.executed);
    }
    assert_eq!(rows[0][3], pose_targets(&ep, parts));
    let g = ep.grasp_point();
    let s = ep.state();
    assert_eq!(rows[0][3][6..9], [g.x - s[0], g.y - s[1], g.z - s[2]]);
    // `objects` says where the two named objects' centres are, not their parts.
    let objects = pose_targets(&ep, PretrainTargets::Objects);
    let c = ep.object_centres();
    assert_eq!(objects[0..3], [c.object.x, c.object.y, c.object.z]);
    assert_eq!(objects[9..12], {
        let d = c.fixture - c.object;
        [d.x, d.y, d.z]
    });
    assert_ne!(objects[0..6], rows[0][3][0..6]);
    // A dataset whose states the simulator no longer reaches is refused, naming it.
    let mut stale = data.clone();
    stale.episodes[0].states[2][0] += 0.01;
    let err = demo_targets(&stale, Path::new("data/stale"), parts).expect_err("stale");
    let msg = err.to_string();
    assert!(
        msg.contains("data/stale") && msg.contains("step 2"),
        "{msg}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_yaw_targets_are_the_errors_the_grasp_and_the_insertion_check() {
    let cfg = smoke(Path::new("unused"), 1);
    for task in TaskName::ALL {
        let ep = Episode::new(task, Condition::Clean, 3, &cfg.sim);
        let [.., grasp, insert] = pose_targets(&ep, PretrainTargets::Objects);
        let layout = ep.layout();
        if layout.symmetry == YawSymmetry::Any {
            assert_eq!(
                [grasp, insert],
                [0.0, 0.0],
                "{task}: round parts have no yaw"
            );
            continue;
        }
        assert_eq!(
            grasp,
            YawSymmetry::Half.error(ep.gripper().yaw, ep.object_yaw()),
            "{task}"
        );
        assert_eq!(
            insert,
            layout.symmetry.error(ep.object_yaw(), layout.target_yaw),
            "{task}"
        );
        assert!(
            grasp.abs() <= std::f32::consts::FRAC_PI_2,
            "{task}: {grasp}"
        );
    }
}

#[test]
fn keypoints_project_onto_the_ground_truth_grasp_region_of_their_view() {
    let cfg = smoke(Path::new("unused"), 1);
    let side = cfg.sim.image_side;
    for task in TaskName::ALL {
        for seed in 0..4 {
            // At the first step the relevant region is the object to grasp: in the head view
            // (and wherever else it is seen) the grasp point's projection lies in its box.
            let ep = Episode::new(task, Condition::Clean, seed, &cfg.sim);
            let frame = ep.frame();
            let points = keypoint_targets(&ep, side);
            let (x, y) = *points[0][0]
                .first()
                .expect("the head camera sees the grasp point");
            let inside = frame.gt_boxes[0]
                .iter()
                .any(|b| b.x0 - 1.0 <= x && x <= b.x1 + 1.0 && b.y0 - 1.0 <= y && y <= b.y1 + 1.0);
            assert!(
                inside,
                "{task} seed {seed}: ({x}, {y}) not in {:?}",
                frame.gt_boxes[0]
            );
            for view in points {
                for (x, y) in view.into_iter().flatten() {
                    assert!((0.0..side as f32).contains(&x) && (0.0..side as f32).contains(&y));
                }
            }
        }
    }
}

#[test]
fn object_keypoints_put_every_object_at_its_centre_distractors_included() {
    let plain = smoke(Path::new("unused"), 1);
    let mut cfg = plain.clone();
    cfg.sim.scene = SceneConfig {
        distractors: 4,
        textured: true,
    };
    let side = cfg.sim.image_side;
    for task in TaskName::ALL {
        let mut extra = 0;
        for seed in 0..6 {
            let ep = Episode::new(task, Condition::Clean, seed, &cfg.sim);
            let bare = Episode::new(task, Condition::Clean, seed, &plain.sim);
            let (c, b) = (ep.object_centres(), bare.object_centres());
            // The same task objects; the scene's distractors come on top of the scenery.
            assert_eq!((c.object, c.fixture), (b.object, b.fixture), "{task}");
            assert!(c.others.len() >= b.others.len(), "{task}");
            extra += c.others.len() - b.others.len();
            let maps = object_keypoints(&ep, side);
            for view in &maps {
                assert_eq!(view.len(), 1, "{task}: one map of every object per view");
            }
            assert!(
                !maps[0][0].is_empty(),
                "{task} seed {seed}: the head camera sees objects"
            );
        }
        assert!(extra > 0, "{task}: some episode has distractors");
    }
}

#[test]
fn stage1_starts_from_the_pretrained_encoder_and_a_saved_one_is_reused() {
    let _guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = temp_dir("init");
    let data = dir.join("data");

    let off = smoke(&data, 0);
    let mut ctx = context(&off, &dir.join("off"));
    assert!(matches!(
        stage1_init(&mut ctx).expect("off"),
        PolicyInit::Scratch
    ));
    assert!(!ctx.run.checkpoint_meta(PRETRAINED).is_file());

    let cfg = smoke(&data, 12);
    let mut ctx = context(&cfg, &dir.join("on"));
    let init = stage1_init(&mut ctx).expect("pretrains");
    assert!(matches!(&init, PolicyInit::From(n) if n == PRETRAINED));
    let weights = ctx.run.checkpoint(PRETRAINED);
    let first = std::fs::read(&weights).expect("saved");
    // The pose loss fell over the pretraining (metrics: first and last training loss).
    let metrics = std::fs::read_to_string(ctx.run.root().join("metrics.jsonl")).expect("metrics");
    let losses: Vec<f64> = metrics
        .lines()
        .filter(|l| l.contains("\"pretrain\""))
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|v| v["loss"].as_f64())
        .collect();
    assert_eq!(losses.len(), 12);
    let head = losses[..3].iter().sum::<f64>() / 3.0;
    let tail = losses[9..].iter().sum::<f64>() / 3.0;
    assert!(tail < head, "pose loss {head} -> {tail}");
    // The pretrained network loads as a policy of this run; a second call reuses it.
    ctx.load_policy(PRETRAINED, &Device::flex()).expect("loads");
    stage1_init(&mut ctx).expect("reuses");
    assert_eq!(
        std::fs::read(&weights).expect("still there"),
        first,
        "not retrained"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn micro_batches_give_the_same_pretraining() {
    let _guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = temp_dir("shards");
    let data = dir.join("data");
    let losses = |shards: usize| -> Vec<f64> {
        let mut cfg = smoke(&data, 3);
        cfg.pretrain.optim.shards = shards;
        cfg.pretrain.keypoint_weight = 1.0;
        let mut ctx = context(&cfg, &dir.join(format!("shards-{shards}")));
        stage1_init(&mut ctx).expect("pretrains");
        let metrics =
            std::fs::read_to_string(ctx.run.root().join("metrics.jsonl")).expect("metrics");
        metrics
            .lines()
            .filter(|l| l.contains("\"pretrain\""))
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .flat_map(|v| [v["loss"].as_f64(), v["val_loss"].as_f64()])
            .flatten()
            .collect()
    };
    let (whole, parts) = (losses(1), losses(4));
    // Three training losses and the final validation loss.
    assert_eq!(whole.len(), 4);
    assert_eq!(whole.len(), parts.len());
    for (a, b) in whole.iter().zip(&parts) {
        assert!(
            (a - b).abs() <= 1e-4 * a.abs().max(1.0),
            "{whole:?} against {parts:?}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every float parameter of a module, in visiting order.
fn parameters<M: burn::module::Module>(m: &M) -> Vec<f32> {
    struct Collect(Vec<f32>);
    impl burn::module::ModuleVisitor for Collect {
        fn visit_float<const D: usize>(
            &mut self,
            p: &burn::module::Param<burn::tensor::Tensor<D>>,
        ) {
            self.0
                .extend(p.val().try_into_vec_as::<f32>().expect("f32 parameter"));
        }
    }
    let mut c = Collect(Vec::new());
    m.visit(&mut c);
    c.0
}

#[test]
fn a_frozen_vision_encoder_leaves_stage1_where_pretraining_put_it() {
    let _guard = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let dir = temp_dir("frozen");
    let mut cfg = smoke(&dir.join("data"), 2);
    cfg.stage1.freeze_vision = true;
    cfg.stage1.optim.steps = 3;
    cfg.stage1.optim.warmup_steps = 1;
    cfg.stage1.optim.val_every = 3;
    cfg.stage1.optim.checkpoint_every = 3;
    let mut ctx = context(&cfg, &dir.join("run"));
    let init = stage1_init(&mut ctx).expect("pretrains");
    let mut stage1 = actgaze_train::policy_stage::PolicyMethod::new(
        &ctx,
        actgaze_core::Stage::Stage1,
        cfg.stage1.optim.clone(),
        init,
        None,
        None,
    );
    actgaze_train::stage_loop::run(&mut ctx, &mut stage1).expect("stage 1");
    let pretrained = ctx.load_policy(PRETRAINED, &Device::flex()).expect("loads");
    let stage1 = ctx.load_policy("stage1", &Device::flex()).expect("loads");
    assert_eq!(
        parameters(&pretrained.prefix.vit),
        parameters(&stage1.prefix.vit),
        "the ViT moved"
    );
    assert_ne!(
        parameters(&pretrained.expert),
        parameters(&stage1.expert),
        "the action expert did not learn"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
