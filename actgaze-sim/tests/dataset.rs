//! Datasets on disk: exact round trips, determinism, rejection of corrupted shards, seeds, the
//! object boxes of format 2 and the refusal of datasets of other format versions.

use std::path::{Path, PathBuf};

use actgaze_core::config::SimConfig;
use actgaze_core::run::sha256_hex;
use actgaze_core::{NormKind, TaskName};
use actgaze_sim::dataset::FORMAT_VERSION;
use actgaze_sim::{DEMO_SEED_LIMIT, Dataset, OBJECTS, Rows, SimError, eval_seeds};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};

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
fn states_and_actions_of_other_widths_round_trip_through_the_shards_and_the_manifest() {
    let cfg = small();
    let mut data =
        Dataset::generate(TaskName::Straw, 2, 3, &cfg, NormKind::ZScore).expect("generates");
    // A 7-wide state and an 8-wide action: the simulator's values, cycled and shifted per
    // dimension, so that a dropped or swapped column shows.
    for ep in &mut data.episodes {
        let widen = |width: usize, rows: &Rows| {
            let values = rows
                .iter()
                .flat_map(|r| (0..width).map(move |d| r[d % r.len()] + d as f32))
                .collect();
            Rows::from_flat(width, values).expect("whole rows")
        };
        ep.states = widen(7, &ep.states);
        ep.actions = widen(8, &ep.actions);
    }
    data.state_names = (0..7).map(|i| format!("q{i}")).collect();
    data.action_names = (0..8).map(|i| format!("a{i}")).collect();
    data.norm_stats =
        actgaze_sim::dataset::fit_norm_stats(&data.episodes, NormKind::ZScore).expect("fits");
    assert_eq!(data.norm_stats.state.dims(), 7);
    assert_eq!(data.norm_stats.action.dims(), 8);
    assert!(!data.has_sim_widths());
    data.episodes_per_shard = 1;
    let dir = tmp("widths");
    let manifest = data.write(&dir).expect("writes");
    assert_eq!(manifest.shapes["state"], "f32 [T, 7]");
    assert_eq!(manifest.shapes["action"], "f32 [T, 8]");
    let back = Dataset::read(&dir).expect("reads");
    assert_eq!(back, data);
    assert_eq!((back.state_dim(), back.action_dim()), (7, 8));
    // The simulator's observation holds its own 5-wide state, so a 7-wide one is refused.
    let err = back.episodes[0]
        .observation(0, 32, &back.instruction)
        .expect_err("7 wide");
    assert!(err.to_string().contains("7 wide"), "{err}");
    // Episodes of different widths are not one dataset.
    let mut mixed = data.clone();
    mixed.episodes[1].actions =
        Rows::from_flat(5, vec![0.0; 5 * mixed.episodes[1].len()]).expect("whole rows");
    let err = actgaze_sim::dataset::fit_norm_stats(&mixed.episodes, NormKind::ZScore)
        .expect_err("mixed widths");
    assert!(err.to_string().contains("episode 1"), "{err}");
    let err = mixed.write(&tmp("mixed")).expect_err("mixed widths");
    assert!(err.to_string().contains("episode 1"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
    std::fs::remove_dir_all(tmp("mixed")).ok();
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

/// One tensor of a shard, owned: dtype, shape, bytes.
type Owned = (Dtype, Vec<usize>, Vec<u8>);

/// Rewrites shard 0 of the dataset in `dir` tensor by tensor through `edit` (`None` drops the
/// tensor), sets the manifest's format version to `version`, removes the manifest's shape entries
/// `drop_shapes`, and fixes the shard's size and checksum there, so only the edit is wrong.
fn rewrite_shard(
    dir: &Path,
    version: u32,
    drop_shapes: &[&str],
    edit: impl Fn(&str, Owned) -> Option<Owned>,
) {
    let shard = dir.join("shard-00000.safetensors");
    let bytes = std::fs::read(&shard).expect("shard");
    let st = SafeTensors::deserialize(&bytes).expect("safetensors");
    let owned: Vec<(String, Owned)> = st
        .tensors()
        .into_iter()
        .filter_map(|(name, t)| {
            let o = (t.dtype(), t.shape().to_vec(), t.data().to_vec());
            edit(&name, o).map(|o| (name, o))
        })
        .collect();
    let views: Vec<(String, TensorView<'_>)> = owned
        .iter()
        .map(|(n, (d, s, b))| (n.clone(), TensorView::new(*d, s.clone(), b).expect("view")))
        .collect();
    let out = safetensors::serialize(views, None).expect("serialize");
    std::fs::write(&shard, &out).expect("write shard");
    let path = dir.join("manifest.json");
    let text = std::fs::read_to_string(&path).expect("manifest");
    let mut m: serde_json::Value = serde_json::from_str(&text).expect("json");
    m["format_version"] = serde_json::json!(version);
    m["shards"][0]["bytes"] = serde_json::json!(out.len());
    m["shards"][0]["sha256"] = serde_json::json!(sha256_hex(&out));
    for k in drop_shapes {
        m["shapes"]
            .as_object_mut()
            .expect("shapes is a map")
            .remove(*k)
            .expect("the shape is listed");
    }
    std::fs::write(&path, m.to_string()).expect("write manifest");
}

#[test]
fn object_boxes_round_trip_through_format_2() {
    let data =
        Dataset::generate(TaskName::Straw, 2, 5, &small(), NormKind::ZScore).expect("generates");
    for e in &data.episodes {
        assert!(e.has_object_boxes());
        assert_eq!(e.object_boxes.len(), e.len());
        assert!(
            e.object_boxes[0][0].iter().all(Option::is_some),
            "both objects in the first head view"
        );
        assert!(
            e.object_boxes
                .iter()
                .flatten()
                .flatten()
                .any(Option::is_none),
            "some object is out of some view at some step"
        );
    }
    let dir = tmp("objects");
    let manifest = data.write(&dir).expect("writes");
    assert_eq!(manifest.format_version, FORMAT_VERSION);
    assert_eq!(FORMAT_VERSION, 2);
    assert_eq!(manifest.shapes["object_boxes"], "f32 [T, 3, 2, 4]");
    assert_eq!(manifest.shapes["object_visible"], "u8 [T, 3, 2]");
    let back = Dataset::read(&dir).expect("reads");
    assert_eq!(back.episodes[0].object_boxes, data.episodes[0].object_boxes);
    assert!(
        back.episodes == data.episodes,
        "every episode round-trips exactly"
    );

    // The tensors on disk: flags 0/1 and zero boxes where not visible.
    let bytes = std::fs::read(dir.join("shard-00000.safetensors")).expect("shard");
    let st = SafeTensors::deserialize(&bytes).expect("safetensors");
    let t = data.episodes[0].len();
    let flags = st.tensor("ep000000.object_visible").expect("flags");
    assert_eq!(
        (flags.dtype(), flags.shape()),
        (Dtype::U8, &[t, 3, OBJECTS][..])
    );
    let boxes = st.tensor("ep000000.object_boxes").expect("boxes");
    assert_eq!(
        (boxes.dtype(), boxes.shape()),
        (Dtype::F32, &[t, 3, OBJECTS, 4][..])
    );
    for (i, (&f, b)) in flags
        .data()
        .iter()
        .zip(boxes.data().chunks_exact(16))
        .enumerate()
    {
        let slot = data.episodes[0].object_boxes[i / 6][(i / 2) % 3][i % 2];
        assert_eq!(f == 1, slot.is_some(), "slot {i}");
        if f == 0 {
            assert!(
                b.iter().all(|&x| x == 0),
                "slot {i}: zeros where not visible"
            );
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_dataset_of_an_older_format_version_is_refused_and_must_be_regenerated() {
    let data =
        Dataset::generate(TaskName::Hose, 2, 9, &small(), NormKind::ZScore).expect("generates");
    let dir = tmp("format1");
    data.write(&dir).expect("writes");
    // An episode without object boxes (as read from a LeRobot dataset without them) cannot be
    // written.
    let mut bare = data.clone();
    bare.episodes[1].object_boxes.clear();
    assert!(!bare.episodes[1].has_object_boxes());
    let err = bare
        .write(&tmp("format1-rewrite"))
        .expect_err("format 2 needs object boxes");
    assert!(
        err.to_string().contains("episode 1 has no object boxes"),
        "{err}"
    );
    // A format-1 dataset, as older versions wrote it: no object tensors, version 1.
    rewrite_shard(&dir, 1, &["object_visible", "object_boxes"], |name, t| {
        (!name.ends_with(".object_visible") && !name.ends_with(".object_boxes")).then_some(t)
    });
    let path = dir.join("manifest.json");
    let err = Dataset::read(&dir).expect_err("format 1 is no longer read");
    let text = err.to_string();
    match &err {
        SimError::FormatVersion {
            path: p,
            found: 1,
            expected: 2,
        } => assert_eq!(p, &path),
        _ => panic!("expected a format-version error, got {err}"),
    }
    for part in [
        path.display().to_string().as_str(),
        "`format_version`",
        "older version",
        "must be regenerated",
        "delete the directory",
        dir.display().to_string().as_str(),
        "cargo xtask train",
    ] {
        assert!(text.contains(part), "`{part}` missing from: {text}");
    }

    // Format 2 without the object tensors is corrupt, naming the tensor.
    let text = std::fs::read_to_string(&path).expect("manifest");
    let mut m: serde_json::Value = serde_json::from_str(&text).expect("json");
    m["format_version"] = serde_json::json!(2);
    std::fs::write(&path, m.to_string()).expect("write");
    let err = Dataset::read(&dir).expect_err("format 2 without object tensors");
    assert!(err.to_string().contains("ep000000.object_visible"), "{err}");

    m["format_version"] = serde_json::json!(3);
    std::fs::write(&path, m.to_string()).expect("write");
    let err = Dataset::read(&dir).expect_err("unknown version");
    assert!(
        matches!(
            err,
            SimError::FormatVersion {
                found: 3,
                expected: 2,
                ..
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("newer version"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn corrupt_object_tensors_are_refused_with_the_tensor_named() {
    let data =
        Dataset::generate(TaskName::Lego, 1, 2, &small(), NormKind::ZScore).expect("generates");
    let t = data.episodes[0].len();
    let first_visible = data.episodes[0]
        .object_boxes
        .iter()
        .flatten()
        .flatten()
        .position(Option::is_some)
        .expect("a visible object");
    let dir = tmp("objcorrupt");
    type Edit = Box<dyn Fn(&str, Owned) -> Option<Owned>>;
    let cases: Vec<(&str, Edit)> = vec![
        (
            "wrong shape",
            Box::new(move |name, (d, s, b)| {
                Some(if name == "ep000000.object_boxes" {
                    (d, vec![t, 3, 8], b)
                } else {
                    (d, s, b)
                })
            }),
        ),
        (
            "wrong dtype",
            Box::new(move |name, (d, s, b)| {
                Some(if name == "ep000000.object_visible" {
                    (Dtype::I8, s, b)
                } else {
                    (d, s, b)
                })
            }),
        ),
        (
            "flag 2",
            Box::new(move |name, (d, s, mut b)| {
                if name == "ep000000.object_visible" {
                    b[first_visible] = 2;
                }
                Some((d, s, b))
            }),
        ),
        (
            "x1 < x0",
            Box::new(move |name, (d, s, mut b)| {
                if name == "ep000000.object_boxes" {
                    let o = first_visible * 16 + 8; // x1
                    b[o..o + 4].copy_from_slice(&(-1.0f32).to_le_bytes());
                }
                Some((d, s, b))
            }),
        ),
        (
            "NaN y1",
            Box::new(move |name, (d, s, mut b)| {
                if name == "ep000000.object_boxes" {
                    let o = first_visible * 16 + 12; // y1
                    b[o..o + 4].copy_from_slice(&f32::NAN.to_le_bytes());
                }
                Some((d, s, b))
            }),
        ),
    ];
    for (what, edit) in cases {
        data.write(&dir).expect("writes");
        Dataset::read(&dir).expect("valid before the edit");
        rewrite_shard(&dir, 2, &[], edit);
        let err = Dataset::read(&dir).expect_err(what);
        let tensor = match what {
            "wrong dtype" | "flag 2" => "ep000000.object_visible",
            _ => "ep000000.object_boxes",
        };
        assert!(
            matches!(&err, SimError::Corrupt { field, .. } if field == tensor),
            "{what}: {err}"
        );
        assert!(
            err.to_string().contains("shard-00000.safetensors"),
            "{what}: {err}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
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
    // S_GT frames of every report stay what they were. LEGO's was pinned again when the keyed
    // parts got their own capture radius (`sim.difficulty.keyed_pixels`) and squaring jaws,
    // and again when its mating brick was set square to the table; straw's, a round part, did
    // not change then, and was pinned again when straw got its own capture radius
    // (`sim.difficulty.tasks.straw.pixels`). LEGO's own yaw grasp tolerance
    // (`sim.difficulty.tasks.lego.grasp_yaw_deg = 15`) left its recording as it was.
    let expected = [
        (
            TaskName::Straw,
            "97e0580d05e05f83a73bb6d99e1e8a96d6175914d2241ca7644bdcb199ee1f3a",
        ),
        (
            TaskName::Lego,
            "dbf589ee88f7278afc252f89247cb388dbb903f54dd8b8bcd51dda5691dcf2b0",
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

#[test]
fn a_written_dataset_of_one_instruction_is_byte_for_byte_what_it_was() {
    let mut data =
        Dataset::generate(TaskName::Straw, 2, 3, &small(), NormKind::ZScore).expect("generates");
    data.episodes_per_shard = 1;
    let dir = tmp("bytes");
    data.write(&dir).expect("writes");
    // The manifest's `shapes` map is written in hash order, so it is compared as a value
    // (serde_json's map sorts its keys); every shard byte for byte.
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).expect("manifest"))
            .expect("json");
    let mut got = vec![sha256_hex(manifest.to_string().as_bytes())];
    for s in 0..2 {
        let shard = std::fs::read(dir.join(format!("shard-{s:05}.safetensors"))).expect("shard");
        got.push(sha256_hex(&shard));
    }
    std::fs::remove_dir_all(&dir).ok();
    // Pinned at the commit before episodes carried their own instruction. The manifest's pin
    // moved when the `[sim]` it records gained straw's own capture radius, and again when it
    // gained `[sim.scene]` (off here); the shards did not.
    assert_eq!(
        got,
        [
            "17246e996061d8f3a4cf0b9a999c51354b2df472f99cd4e73c011f0eaeb17d3b",
            "2151eb65aa7e56f5ba2cc8552ffd917c8a4f3da3a602099168304366bfc4b50d",
            "b87f14a1542b0a716b6c7fbe8253b63d694ad17a1874070206249b7436d01d34",
        ]
    );
}

#[test]
fn episodes_of_their_own_instructions_round_trip_and_only_those_are_recorded_per_episode() {
    let mut data =
        Dataset::generate(TaskName::Straw, 3, 3, &small(), NormKind::ZScore).expect("generates");
    assert!(
        data.episodes
            .iter()
            .all(|e| e.instruction == data.instruction),
        "the simulator's episodes follow their task's instruction"
    );
    data.episodes[1].instruction = "pick up the cup".into();
    data.episodes_per_shard = 3;
    assert_eq!(
        data.instructions(),
        [data.instruction.as_str(), "pick up the cup"]
    );
    let dir = tmp("instructions");
    let manifest = data.write(&dir).expect("writes");
    let own: Vec<Option<&str>> = manifest.shards[0]
        .episodes
        .iter()
        .map(|e| e.instruction.as_deref())
        .collect();
    assert_eq!(own, [None, Some("pick up the cup"), None]);
    let text = std::fs::read_to_string(dir.join("manifest.json")).expect("manifest");
    assert_eq!(text.matches("\"instruction\"").count(), 2, "{text}");
    let back = Dataset::read(&dir).expect("reads");
    std::fs::remove_dir_all(&dir).ok();
    assert!(back == data, "the dataset reads back as written");
    assert_eq!(back.episodes[1].instruction, "pick up the cup");
}
