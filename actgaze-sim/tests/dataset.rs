//! Datasets on disk: exact round trips, determinism, rejection of corrupted shards, seeds.

use std::path::PathBuf;

use actgaze_core::config::SimConfig;
use actgaze_core::{NormKind, TaskName};
use actgaze_sim::{DEMO_SEED_LIMIT, Dataset, SimError, eval_seeds};

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("actgaze-sim-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn small() -> SimConfig {
    SimConfig {
        image_side: 32,
        ..SimConfig::default()
    }
}

#[test]
fn a_dataset_round_trips_exactly_and_generation_is_deterministic() {
    let cfg = small();
    let data = Dataset::generate(TaskName::Hose, 3, 7, &cfg, NormKind::ZScore).expect("generates");
    assert_eq!(data.episodes.len(), 3);
    assert!(data.episodes.iter().all(|e| e.success && e.len() > 10));
    let again = Dataset::generate(TaskName::Hose, 3, 7, &cfg, NormKind::ZScore).expect("generates");
    assert_eq!(data, again);
    let single = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("pool");
    let serial = single
        .install(|| Dataset::generate(TaskName::Hose, 3, 7, &cfg, NormKind::ZScore))
        .expect("generates");
    assert_eq!(data, serial, "independent of the thread count");

    let mut data = data;
    data.episodes_per_shard = 2;
    let dir = tmp("roundtrip");
    let manifest = data.write(&dir).expect("writes");
    assert_eq!(manifest.shards.len(), 2);
    assert_eq!(manifest.frames, data.frames());
    let back = Dataset::read(&dir).expect("reads");
    assert_eq!(back, data);
    let obs = back.episodes[0]
        .observation(0, 32, &back.instruction)
        .expect("frame 0");
    assert_eq!(obs.images.as_slice().len(), 3 * 3 * 32 * 32);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_flipped_byte_or_a_truncated_shard_is_rejected_with_its_file_named() {
    let data =
        Dataset::generate(TaskName::Straw, 2, 1, &small(), NormKind::Quantile).expect("generates");
    let dir = tmp("corrupt");
    data.write(&dir).expect("writes");
    let shard = dir.join("shard-00000.safetensors");
    let good = std::fs::read(&shard).expect("shard");

    let mut flipped = good.clone();
    let i = flipped.len() / 2;
    flipped[i] ^= 0x01;
    std::fs::write(&shard, &flipped).expect("write");
    let err = Dataset::read(&dir).expect_err("flipped byte");
    assert!(
        matches!(&err, SimError::Corrupt { field, .. } if field == "sha256"),
        "{err}"
    );
    assert!(err.to_string().contains("shard-00000.safetensors"), "{err}");

    std::fs::write(&shard, &good[..good.len() - 100]).expect("write");
    let err = Dataset::read(&dir).expect_err("truncated");
    assert!(
        matches!(&err, SimError::Corrupt { field, .. } if field == "bytes"),
        "{err}"
    );
    assert!(err.to_string().contains("shard-00000.safetensors"), "{err}");

    std::fs::write(&shard, &good).expect("restore");
    Dataset::read(&dir).expect("valid again");
    std::fs::remove_file(&shard).expect("remove");
    let err = Dataset::read(&dir).expect_err("missing shard");
    assert!(err.to_string().contains("shard-00000.safetensors"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_manifest_that_disagrees_with_its_shards_names_the_field() {
    let data =
        Dataset::generate(TaskName::Lego, 2, 3, &small(), NormKind::ZScore).expect("generates");
    let dir = tmp("manifest");
    data.write(&dir).expect("writes");
    let path = dir.join("manifest.json");
    let text = std::fs::read_to_string(&path).expect("manifest");
    let mut m: serde_json::Value = serde_json::from_str(&text).expect("json");
    m["shards"][0]["episodes"][0]["steps"] = serde_json::json!(3);
    std::fs::write(&path, m.to_string()).expect("write");
    let err = Dataset::read(&dir).expect_err("wrong steps");
    assert!(err.to_string().contains("ep000000.images"), "{err}");
    m["shards"][0]["episodes"][0]["steps"] = serde_json::json!(data.episodes[0].len());
    m["episodes"] = serde_json::json!(5);
    std::fs::write(&path, m.to_string()).expect("write");
    let err = Dataset::read(&dir).expect_err("wrong count");
    assert!(
        matches!(&err, SimError::Corrupt { field, .. } if field == "episodes"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn demonstration_and_evaluation_seeds_are_disjoint_and_splits_go_by_episode() {
    for seed in [0u64, 1, 42, 9_999, u64::MAX] {
        for k in [0u64, 1, 199, 5_000] {
            assert!(actgaze_sim::demo_seed(seed, k) < DEMO_SEED_LIMIT);
        }
    }
    assert!(eval_seeds(999_999, 3).is_err());
    assert_eq!(
        eval_seeds(1_000_000, 3).expect("valid"),
        vec![1_000_000, 1_000_001, 1_000_002]
    );

    let data = Dataset::generate(TaskName::Connector, 4, 0, &small(), NormKind::ZScore)
        .expect("generates");
    assert!(data.episodes.iter().all(|e| e.seed < DEMO_SEED_LIMIT));
    let split = data.split(0.25);
    assert_eq!((split.train, split.val), (vec![0, 1, 2], vec![3]));
    assert_eq!(data.norm_stats.state.dims(), 5);
}

#[test]
fn replaying_the_experts_executed_actions_reproduces_a_recorded_episode_bit_for_bit() {
    use actgaze_core::Condition;
    use actgaze_sim::{Episode, Expert, dataset::record_episode};
    let cfg = SimConfig {
        image_side: 32,
        ..SimConfig::default()
    };
    for (task, seed) in [
        (TaskName::Straw, 3),
        (TaskName::Hose, 4),
        (TaskName::Connector, 7),
    ] {
        let rec = record_episode(task, seed, &cfg);
        assert!(rec.success, "{task} seed {seed}");
        // The executed actions, as the recording expert drew them.
        let mut ep = Episode::new(task, Condition::Clean, seed, &cfg);
        let mut expert = Expert::new(seed, &cfg);
        let mut executed = Vec::new();
        while !ep.done() {
            let a = expert.act(&ep);
            executed.push(a.executed);
            ep.step(&a.executed);
        }
        let replay = |actions: &[[f32; actgaze_sim::ACTION_DIM]]| {
            let mut ep = Episode::new(task, Condition::Clean, seed, &cfg);
            let (mut images, mut states, mut phases, mut boxes) = (vec![], vec![], vec![], vec![]);
            for a in actions {
                let f = ep.frame();
                images.extend_from_slice(&f.rgb);
                states.push(f.state);
                phases.push(f.phase);
                boxes.push(f.gt_boxes);
                ep.step(a);
            }
            (images, states, phases, boxes, ep.status())
        };
        let (images, states, phases, boxes, status) = replay(&executed);
        assert_eq!(status, actgaze_sim::Status::Success, "{task}");
        assert!(images == rec.images, "{task}: replayed frames differ");
        assert_eq!(states, rec.states, "{task}");
        assert_eq!(phases, rec.phases, "{task}");
        assert_eq!(boxes, rec.gt_boxes, "{task}");
        // One action changed by a millimetre changes what follows.
        let mut nudged = executed.clone();
        nudged[2][0] += 0.001;
        let (_, nudged_states, ..) = replay(&nudged);
        assert_ne!(nudged_states, rec.states, "{task}");
    }
}

/// SHA-256 of everything a recorded episode holds: images, states, actions, phases and boxes.
fn digest(rec: &actgaze_sim::EpisodeRecord) -> String {
    let mut bytes = rec.images.clone();
    for s in &rec.states {
        bytes.extend(s.iter().flat_map(|x| x.to_le_bytes()));
    }
    for a in &rec.actions {
        bytes.extend(a.iter().flat_map(|x| x.to_le_bytes()));
    }
    bytes.extend(format!("{:?}{:?}{}", rec.phases, rec.gt_boxes, rec.success).into_bytes());
    actgaze_core::run::sha256_hex(&bytes)
}

#[test]
fn clean_held_out_episodes_are_bit_identical_to_the_recordings_before_conditions() {
    use actgaze_core::Condition;
    use actgaze_sim::dataset::{record_episode, record_episode_under};
    let cfg = small();
    let seed = actgaze_sim::sgt_seeds(1_000_000, 1)[0];
    // Pinned from `record_episode` as it was before `record_episode_under` existed: the clean
    // S_GT frames of every report stay what they were.
    let expected = [
        (
            TaskName::Straw,
            "7f8384b5a4eeadd1f1fef83f7ed58e89a77cea52c9a95ceacc22f3524ef544a0",
        ),
        (
            TaskName::Lego,
            "8c6ce447fd40463ba45f46f92eaac06ebb914bef5423bca42c45ec252f335a10",
        ),
    ];
    for (task, want) in expected {
        let clean = record_episode(task, seed, &cfg);
        assert_eq!(digest(&clean), want, "{task}");
        assert!(record_episode_under(task, Condition::Clean, seed, &cfg) == clean);
    }
}

#[test]
fn a_condition_changes_the_images_of_the_held_out_frames_and_nothing_else() {
    use actgaze_core::Condition;
    use actgaze_sim::dataset::{record_episode, record_episode_under};
    let cfg = small();
    let seed = actgaze_sim::sgt_seeds(1_000_000, 1)[0];
    let side = cfg.image_side;
    for task in [TaskName::Lego, TaskName::Straw] {
        let clean = record_episode(task, seed, &cfg);
        for condition in [Condition::Clutter, Condition::Lighting, Condition::Glare] {
            let under = record_episode_under(task, condition, seed, &cfg);
            // The same expert episode: states, actions, phases, outcome.
            assert_eq!(under.len(), clean.len(), "{task} {condition}");
            assert_eq!(under.states, clean.states, "{task} {condition}");
            assert_eq!(under.actions, clean.actions, "{task} {condition}");
            assert_eq!(under.phases, clean.phases, "{task} {condition}");
            assert_eq!(under.success, clean.success, "{task} {condition}");
            // The relevant roles' boxes are the clean ones: distractors never count as
            // relevant, light and glare move no geometry.
            assert_eq!(under.gt_boxes, clean.gt_boxes, "{task} {condition}");
            assert!(
                clean
                    .gt_boxes
                    .iter()
                    .any(|views| views.iter().any(|b| !b.is_empty())),
                "{task}: the episode has relevant boxes to compare"
            );
            // What the cameras see differs, on most frames.
            let changed = (0..clean.len())
                .filter(|&t| under.frame_bytes(t, side) != clean.frame_bytes(t, side))
                .count();
            assert!(
                2 * changed > clean.len(),
                "{task} {condition}: only {changed} of {} frames differ from the clean ones",
                clean.len()
            );
        }
    }
}
