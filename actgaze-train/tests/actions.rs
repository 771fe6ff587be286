//! What the action chunks a policy learns from mean in each `policy.action_space`: delta labels
//! with a hold past the end, absolute targets, and targets relative to the chunk's first state;
//! the normalization fitted over what the network outputs; and a dataset of other widths than
//! the simulator's, whose actions are used as recorded.

use actgaze_core::config::{ABSOLUTE_DIMS, ActionSpace};
use actgaze_core::{ExperimentConfig, TaskName};
use actgaze_sim::dataset::fit_norm_stats;
use actgaze_sim::{ACTION_DIM, Dataset, Rows};
use actgaze_train::data::{DemoData, FrameRef, absolute_action, chunk_action};

fn config(space: ActionSpace) -> ExperimentConfig {
    let mut cfg = ExperimentConfig::default();
    cfg.sim.image_side = 32;
    cfg.policy.action_space = space;
    cfg
}

fn dataset(cfg: &ExperimentConfig) -> Dataset {
    Dataset::generate(TaskName::Straw, 3, 7, &cfg.sim, cfg.data.norm).expect("generates")
}

#[test]
fn relative_targets_are_absolute_targets_minus_the_chunks_first_state() {
    let cfg = config(ActionSpace::Relative);
    let data = dataset(&cfg);
    let ep = &data.episodes[0];
    let h = cfg.policy.chunk;
    for t in [0, ep.len() / 2, ep.len() - 1] {
        for k in 0..h {
            let rel = chunk_action(ep, t, k, ActionSpace::Relative);
            let abs = chunk_action(ep, t, k, ActionSpace::Absolute);
            assert_eq!(abs, absolute_action(ep, (t + k).min(ep.len() - 1)));
            for d in 0..ACTION_DIM {
                let back = if d < ABSOLUTE_DIMS {
                    rel[d] + ep.states[t][d]
                } else {
                    rel[d]
                };
                assert!((back - abs[d]).abs() < 1e-6, "t {t} k {k} dim {d}");
            }
        }
        // The chunk's first step is the delta label itself (up to rounding).
        let rel = chunk_action(ep, t, 0, ActionSpace::Relative);
        let delta = chunk_action(ep, t, 0, ActionSpace::Delta);
        for d in 0..ACTION_DIM {
            assert!((rel[d] - delta[d]).abs() < 1e-6, "t {t} dim {d}");
        }
    }
    // Past the end: deltas hold still with the last grip, targets hold the last target.
    let end = ep.len() - 1;
    let hold = chunk_action(ep, end, 3, ActionSpace::Delta);
    assert_eq!(hold[..ACTION_DIM - 1], [0.0; ACTION_DIM - 1]);
    assert_eq!(hold[ACTION_DIM - 1], ep.actions[end][ACTION_DIM - 1]);
    assert_eq!(
        chunk_action(ep, end, 3, ActionSpace::Absolute),
        absolute_action(ep, end)
    );
}

#[test]
fn chunks_are_normalized_over_what_the_network_outputs() {
    for space in [
        ActionSpace::Delta,
        ActionSpace::Absolute,
        ActionSpace::Relative,
    ] {
        let cfg = config(space);
        let data = DemoData::new(dataset(&cfg), &cfg);
        let h = cfg.policy.chunk;
        // Denormalizing a training chunk gives back the unnormalized actions.
        let frame = FrameRef { episode: 1, t: 4 };
        let mut chunk = data.action_chunk(frame);
        data.norm.action.denormalize(&mut chunk);
        let ep = &data.dataset.episodes[1];
        for (k, step) in chunk.chunks(ACTION_DIM).enumerate() {
            let want = chunk_action(ep, 4, k, space);
            for d in 0..ACTION_DIM {
                assert!((step[d] - want[d]).abs() < 1e-4, "{space:?} k {k} dim {d}");
            }
        }
        // Over every chunk of every episode, each pose dimension has mean ~0 and std ~1 for
        // the target spaces (fitted over them), whatever the spread of the raw values.
        if space.is_target() {
            let (mut sum, mut sq, mut n) = ([0.0f64; ACTION_DIM], [0.0f64; ACTION_DIM], 0.0);
            for e in 0..data.dataset.episodes.len() {
                for t in 0..data.dataset.episodes[e].len() {
                    let c = data.action_chunk(FrameRef { episode: e, t });
                    let steps = if space == ActionSpace::Relative { h } else { 1 };
                    for step in c.chunks(ACTION_DIM).take(steps) {
                        for d in 0..ACTION_DIM {
                            sum[d] += f64::from(step[d]);
                            sq[d] += f64::from(step[d]).powi(2);
                        }
                        n += 1.0;
                    }
                }
            }
            for d in 0..ABSOLUTE_DIMS {
                let mean = sum[d] / n;
                let std = (sq[d] / n - mean * mean).sqrt();
                assert!(
                    mean.abs() < 0.05 && (std - 1.0).abs() < 0.05,
                    "{space:?} dim {d}: {mean} {std}"
                );
            }
        }
    }
}

/// The simulator's episodes with a 7-wide state and an 8-wide action (a foreign robot's).
fn wide(cfg: &ExperimentConfig) -> Dataset {
    let mut data = dataset(cfg);
    for ep in &mut data.episodes {
        let widen = |width: usize, rows: &Rows| {
            let values = rows
                .iter()
                .enumerate()
                .flat_map(|(t, r)| (0..width).map(move |d| r[d % r.len()] + (d + t) as f32))
                .collect();
            Rows::from_flat(width, values).expect("whole rows")
        };
        ep.states = widen(7, &ep.states);
        ep.actions = widen(8, &ep.actions);
    }
    data.state_names = (0..7).map(|i| format!("q{i}")).collect();
    data.action_names = (0..8).map(|i| format!("a{i}")).collect();
    data.norm_stats = fit_norm_stats(&data.episodes, cfg.data.norm).expect("fits");
    data
}

#[test]
fn a_dataset_of_other_widths_is_batched_at_its_widths_with_its_actions_as_recorded() {
    for space in [
        ActionSpace::Delta,
        ActionSpace::Absolute,
        ActionSpace::Relative,
    ] {
        let cfg = config(space);
        let data = DemoData::new(wide(&cfg), &cfg);
        assert!(data.recorded_actions, "{space:?}");
        // The dataset's own statistics: nothing is refitted over transformed chunks.
        assert_eq!(data.norm, data.dataset.norm_stats, "{space:?}");
        let h = cfg.policy.chunk;
        let ep = &data.dataset.episodes[1];
        let end = ep.len() - 1;
        // Inside the episode and past its end (the last action repeated).
        for t in [0, 4, end] {
            let mut chunk = data.action_chunk(FrameRef { episode: 1, t });
            assert_eq!(chunk.len(), h * 8);
            data.norm.action.denormalize(&mut chunk);
            for (k, step) in chunk.chunks(8).enumerate() {
                let want = &ep.actions[(t + k).min(end)];
                for d in 0..8 {
                    assert!(
                        (step[d] - want[d]).abs() < 1e-4,
                        "{space:?} t {t} k {k} dim {d}: {} against {}",
                        step[d],
                        want[d]
                    );
                }
            }
        }
        let device = burn::tensor::Device::flex();
        let frames = [FrameRef { episode: 0, t: 1 }, FrameRef { episode: 1, t: 2 }];
        let batch = data.batch(&frames, &device).expect("batch");
        assert_eq!(batch.actions.dims(), [2, h, 8], "{space:?}");
        assert_eq!(batch.obs.state.dims(), [2, 7], "{space:?}");
    }
    // The simulator's widths keep the simulator's transforms.
    let cfg = config(ActionSpace::Absolute);
    assert!(!DemoData::new(dataset(&cfg), &cfg).recorded_actions);
}
