//! Demonstration data for training: the dataset (generated on first use and cached on disk),
//! the train/validation split by episode, the instruction tokenizer, and batches of frames with
//! their normalized action chunks, at the dataset's state and action widths.

use std::path::{Path, PathBuf};

use actgaze_core::config::{ABSOLUTE_DIMS, ActionSpace};
use actgaze_core::{Condition, ExperimentConfig, MultiViewImage, NormStats, Normalizer, TaskName};
use actgaze_policy::{Frame, Observation, Tokenizer, build_observation};
use actgaze_sim::{Dataset, Episode, EpisodeRecord, Expert, Split};
use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;

use crate::error::Result;

/// One frame of a demonstration: episode index in the dataset and step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct FrameRef {
    /// Index into `Dataset::episodes`.
    pub episode: usize,
    /// Step within the episode.
    pub t: usize,
}

/// A training batch.
#[derive(Debug, Clone)]
pub struct TrainBatch {
    /// Images `[batch, views, 3, side, side]`, normalized state `[batch, S]` (`S` the dataset's
    /// state width), instruction tokens.
    pub obs: Observation,
    /// Normalized target action chunks `[batch, chunk, A]` (`A` the dataset's action width).
    pub actions: Tensor<3>,
    /// Which frames the batch holds (named in errors).
    pub frames: Vec<FrameRef>,
}

/// The cache directory of a task's demonstrations under `cfg.data.dir`: one directory per task,
/// size, seed, image side and `[sim]` (the first 8 hex digits of its JSON's SHA-256), so that
/// presets and calibrations never read each other's data.
pub fn dataset_dir(cfg: &ExperimentConfig, task: TaskName) -> PathBuf {
    let sim = serde_json::to_vec(&cfg.sim).expect("the [sim] section serializes");
    let digest = actgaze_core::run::sha256_hex(&sim);
    cfg.data.dir.join(format!(
        "{task}-n{}-s{}-px{}-sim{}",
        cfg.data.demos_per_task,
        cfg.seed,
        cfg.sim.image_side,
        &digest[..8]
    ))
}

/// Reads the task's dataset from `dir`, or generates and writes it when `dir` holds none.
///
/// A directory that holds a dataset which does not match the config (task, episode count,
/// simulator settings) is an error rather than silently reused, and so is one of another format
/// version (one written by an older version of actgaze must be regenerated: the error names its
/// manifest and says so).
///
/// # Errors
/// Dataset read, validation, generation and write errors, each naming the file.
pub fn ensure_dataset(cfg: &ExperimentConfig, task: TaskName, dir: &Path) -> Result<Dataset> {
    if dir.join("manifest.json").is_file() {
        let data = Dataset::read(dir)?;
        let mismatch = if data.task != task {
            Some(format!("holds task {}, not {task}", data.task))
        } else if data.episodes.len() != cfg.data.demos_per_task {
            Some(format!(
                "holds {} episodes, the config asks for data.demos_per_task = {}",
                data.episodes.len(),
                cfg.data.demos_per_task
            ))
        } else if data.sim != cfg.sim {
            Some("was generated with other [sim] settings".to_string())
        } else {
            None
        };
        if let Some(why) = mismatch {
            return Err(crate::TrainError::RunDir {
                path: dir.to_path_buf(),
                reason: format!("the cached dataset {why}; delete it or change data.dir"),
            });
        }
        return Ok(data);
    }
    let data = generate(cfg, task)?;
    data.write(dir)?;
    Ok(data)
}

/// The task's demonstrations as the config asks for them (count, seed, simulator, statistics,
/// shard size).
fn generate(cfg: &ExperimentConfig, task: TaskName) -> Result<Dataset> {
    let mut data = Dataset::generate(
        task,
        cfg.data.demos_per_task,
        cfg.seed,
        &cfg.sim,
        cfg.data.norm,
    )?;
    data.episodes_per_shard = cfg.data.episodes_per_shard;
    Ok(data)
}

/// The tokenizer over every task's instruction, so one vocabulary serves all tasks.
pub fn task_tokenizer(max_tokens: usize) -> Tokenizer {
    dataset_tokenizer(max_tokens, &[])
}

/// The tokenizer over every task's instruction and `instructions` (a dataset's:
/// [`Dataset::instructions`], every task of a LeRobot dataset); for the simulator's own data,
/// whose instruction is one of the tasks', the same vocabulary as [`task_tokenizer`].
pub fn dataset_tokenizer(max_tokens: usize, instructions: &[&str]) -> Tokenizer {
    let all: Vec<&str> = TaskName::ALL
        .iter()
        .map(|&t| actgaze_sim::tasks::instruction(t))
        .chain(instructions.iter().copied())
        .collect();
    Tokenizer::fit(&all, max_tokens)
}

/// Reads the LeRobot v3.0 dataset `dir` with the config's `[data.lerobot]` keys, image side,
/// normalization, and (for a dataset not exported by actgaze) `[sim]` and `task`.
///
/// A dataset that actgaze exported from the simulator must hold the config's task.
///
/// # Errors
/// [`crate::TrainError::LeRobot`] naming the file and field;
/// [`crate::TrainError::RunDir`] for a dataset of another task.
pub fn read_lerobot(cfg: &ExperimentConfig, dir: &Path) -> Result<actgaze_lerobot::LeRobotData> {
    let keys = &cfg.data.lerobot;
    let read_cfg = actgaze_lerobot::ReadConfig {
        cameras: keys.cameras(),
        state_key: keys.state.clone(),
        action_key: keys.action.clone(),
        image_side: cfg.sim.image_side,
        resize: keys.resize,
        norm: cfg.data.norm,
        sim: cfg.sim.clone(),
        task: cfg.task,
    };
    let read = actgaze_lerobot::read_dataset(dir, &read_cfg)?;
    if read.from_simulator && read.dataset.task != cfg.task {
        return Err(crate::TrainError::RunDir {
            path: dir.to_path_buf(),
            reason: format!(
                "the dataset holds task {}, the config's task is {}; pass --task {}",
                read.dataset.task, cfg.task, read.dataset.task
            ),
        });
    }
    if read.dataset.episodes.len() < 2 {
        return Err(crate::TrainError::RunDir {
            path: dir.to_path_buf(),
            reason: format!(
                "holds {} episode; training needs at least 2 (one is held out for validation)",
                read.dataset.episodes.len()
            ),
        });
    }
    Ok(read)
}

/// The absolute target of step `t` of `ep` (a simulator episode): its state's pose plus its
/// delta label on the first [`ABSOLUTE_DIMS`] dimensions, the label as it is on the others.
pub fn absolute_action(ep: &EpisodeRecord, t: usize) -> Vec<f32> {
    let mut a = ep.actions[t].to_vec();
    for (v, s) in a.iter_mut().zip(&ep.states[t]).take(ABSOLUTE_DIMS) {
        *v += s;
    }
    a
}

/// Step `k` of the chunk that starts at step `t` of `ep` (a simulator episode: 5-wide
/// `[x, y, z, yaw, opening]` states and `[dx, dy, dz, dyaw, grip]` deltas) in `space`
/// (unnormalized): the delta label (a hold past the end), the absolute target, or the target
/// relative to `state_t`. A dataset of other widths takes [`recorded_action`] instead.
pub fn chunk_action(ep: &EpisodeRecord, t: usize, k: usize, space: ActionSpace) -> Vec<f32> {
    let end = ep.len() - 1;
    match space {
        ActionSpace::Delta => match ep.actions.get(t + k) {
            Some(a) => a.to_vec(),
            None => {
                let last = ep.actions.width() - 1;
                let mut hold = vec![0.0; ep.actions.width()];
                hold[last] = ep.actions[end][last];
                hold
            }
        },
        ActionSpace::Absolute => absolute_action(ep, (t + k).min(end)),
        ActionSpace::Relative => {
            let mut a = absolute_action(ep, (t + k).min(end));
            for (v, s) in a.iter_mut().zip(&ep.states[t]).take(ABSOLUTE_DIMS) {
                *v -= s;
            }
            a
        }
    }
}

/// Step `k` of the chunk that starts at step `t` of `ep` as recorded: the action of step
/// `t + k`, the episode's last action past its end (LeRobot's padding). What the chunks of a
/// dataset whose widths are not the simulator's hold, whatever `policy.action_space` says.
pub fn recorded_action(ep: &EpisodeRecord, t: usize, k: usize) -> &[f32] {
    &ep.actions[(t + k).min(ep.len() - 1)]
}

/// `at(episode)` at every step of every demonstration, by replaying its recorded expert (the
/// same seeded noise, so the replay passes through exactly the recorded states): what the
/// simulator knows at each frame, for targets the dataset does not store.
///
/// # Errors
/// [`crate::TrainError::RunDir`] naming the dataset directory `dir`, the episode seed and the
/// step where a replayed state differs from the recorded one: a dataset from other simulator
/// code.
pub fn replay_demos<T>(
    data: &Dataset,
    dir: &Path,
    at: impl Fn(&Episode) -> T,
) -> Result<Vec<Vec<T>>> {
    data.episodes
        .iter()
        .map(|rec| {
            let mut ep = Episode::new(data.task, Condition::Clean, rec.seed, &data.sim);
            let mut expert = Expert::new(rec.seed, &data.sim);
            let mut rows = Vec::with_capacity(rec.len());
            for (t, s) in rec.states.iter().enumerate() {
                if ep.state().as_slice() != s {
                    return Err(crate::TrainError::RunDir {
                        path: dir.to_path_buf(),
                        reason: format!(
                            "episode seed {} step {t}: replaying the expert does not reach the \
                             recorded state (a dataset from other simulator code: delete it)",
                            rec.seed
                        ),
                    });
                }
                rows.push(at(&ep));
                let a = expert.act(&ep);
                ep.step(&a.executed);
            }
            Ok(rows)
        })
        .collect()
}

/// A dataset prepared for training.
#[derive(Debug, Clone)]
pub struct DemoData {
    /// The demonstrations.
    pub dataset: Dataset,
    /// Episode split.
    pub split: Split,
    /// Instruction tokenizer.
    pub tokenizer: Tokenizer,
    /// Normalization statistics (the dataset's).
    pub norm: NormStats,
    /// Action chunk length `H`.
    pub chunk: usize,
    /// What the chunks' actions mean (`policy.action_space`), for a dataset of the simulator's
    /// widths; see [`DemoData::recorded_actions`].
    pub action_space: ActionSpace,
    /// Whether the chunks are the recorded actions ([`recorded_action`]) whatever
    /// `action_space` says: a dataset whose state or action width is not the simulator's 5
    /// ([`Dataset::has_sim_widths`]), to which the simulator's pose transforms do not apply.
    pub recorded_actions: bool,
    train: Vec<FrameRef>,
    val: Vec<FrameRef>,
}

impl DemoData {
    /// Prepares `dataset` with the config's split, chunk length and tokenizer. The chunks are
    /// in `policy.action_space` for a dataset of the simulator's widths and the recorded
    /// actions for any other ([`DemoData::recorded_actions`]).
    pub fn new(dataset: Dataset, cfg: &ExperimentConfig) -> Self {
        let split = dataset.split(cfg.data.val_fraction);
        let frames = |eps: &[usize]| -> Vec<FrameRef> {
            eps.iter()
                .flat_map(|&e| {
                    (0..dataset.episodes[e].len()).map(move |t| FrameRef { episode: e, t })
                })
                .collect()
        };
        let (train, val) = (frames(&split.train), frames(&split.val));
        let mut norm = dataset.norm_stats.clone();
        let space = cfg.policy.action_space;
        // Recorded actions are what the dataset's own statistics were fitted over.
        let recorded_actions = !dataset.has_sim_widths();
        if space.is_target() && !recorded_actions {
            // The statistics of what the network outputs: the absolute targets, or every step
            // of every chunk relative to its first state.
            let steps = if space == ActionSpace::Relative {
                cfg.policy.chunk
            } else {
                1
            };
            let rows: Vec<Vec<f32>> = dataset
                .episodes
                .iter()
                .flat_map(|e| {
                    (0..e.len())
                        .flat_map(move |t| (0..steps).map(move |k| chunk_action(e, t, k, space)))
                })
                .collect();
            // The dataset's own statistics were fitted over the same (validated, finite) states
            // and labels, so this fit cannot meet an empty or non-finite row.
            if let Ok(action) = Normalizer::fit(cfg.data.norm, &rows, dataset.action_dim()) {
                norm.action = action;
            }
        }
        DemoData {
            norm,
            action_space: cfg.policy.action_space,
            recorded_actions,
            tokenizer: dataset_tokenizer(cfg.policy.max_language_tokens, &dataset.instructions()),
            chunk: cfg.policy.chunk,
            split,
            train,
            val,
            dataset,
        }
    }

    /// Training frames.
    pub fn train_frames(&self) -> &[FrameRef] {
        &self.train
    }

    /// Validation frames.
    pub fn val_frames(&self) -> &[FrameRef] {
        &self.val
    }

    /// `n` training frames drawn uniformly with replacement.
    pub fn sample_train(&self, n: usize, rng: &mut impl Rng) -> Vec<FrameRef> {
        (0..n)
            .map(|_| self.train[rng.random_range(0..self.train.len())])
            .collect()
    }

    /// At most `n` validation frames spread evenly over the validation set (deterministic).
    pub fn val_subset(&self, n: usize) -> Vec<FrameRef> {
        let len = self.val.len();
        if len <= n {
            return self.val.clone();
        }
        (0..n).map(|i| self.val[i * len / n]).collect()
    }

    /// The normalized action chunk `[H, A]` starting at `frame`; past the episode's end the chunk
    /// is padded with "hold" actions (no motion, the last gripper command), so the policy learns
    /// to stay put once the task is done.
    ///
    /// With [`ActionSpace::Absolute`] step `k` is the target pose `state_{t+k} + delta_{t+k}`
    /// (and the grip command), and the hold past the end is the last target; with
    /// [`ActionSpace::Relative`] the same target minus `state_t` (see [`chunk_action`]). With
    /// [`DemoData::recorded_actions`] step `k` is the recorded action of step `t + k`, the last
    /// one past the end ([`recorded_action`]).
    pub fn action_chunk(&self, frame: FrameRef) -> Vec<f32> {
        self.chunk_of(&self.dataset.episodes[frame.episode], frame.t)
    }

    /// [`DemoData::action_chunk`] of step `t` of any episode of this dataset's kind (a held-out
    /// one too), normalized with this dataset's statistics.
    pub fn chunk_of(&self, ep: &EpisodeRecord, t: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.chunk * ep.actions.width());
        for k in 0..self.chunk {
            if self.recorded_actions {
                out.extend_from_slice(recorded_action(ep, t, k));
            } else {
                out.extend_from_slice(&chunk_action(ep, t, k, self.action_space));
            }
        }
        self.norm.action.normalize(&mut out);
        out
    }

    /// The host images of `frames`, `[views, 3, side, side]` each.
    ///
    /// # Errors
    /// Frame decoding errors.
    pub fn images(&self, frames: &[FrameRef]) -> Result<Vec<MultiViewImage>> {
        let side = self.dataset.image_side();
        Ok(frames
            .iter()
            .map(|f| self.dataset.episodes[f.episode].frame_image(f.t, side))
            .collect::<std::result::Result<Vec<_>, _>>()?)
    }

    /// The mean RGB colour over the first frame of every episode (the `dataset_mean` mask fill).
    pub fn mean_colour(&self) -> [f32; 3] {
        let side = self.dataset.image_side();
        let plane = side * side;
        let mut sum = [0.0f64; 3];
        let mut n = 0usize;
        for ep in &self.dataset.episodes {
            let bytes = ep.frame_bytes(0, side);
            for view in bytes.chunks_exact(3 * plane) {
                for (c, channel) in view.chunks_exact(plane).enumerate() {
                    sum[c] += channel.iter().map(|&b| b as f64).sum::<f64>();
                }
                n += plane;
            }
        }
        let n = (n.max(1) as f64) * 255.0;
        [
            (sum[0] / n) as f32,
            (sum[1] / n) as f32,
            (sum[2] / n) as f32,
        ]
    }

    /// The batch of `frames` on `device`.
    ///
    /// # Errors
    /// Frame decoding or observation-building errors.
    pub fn batch(&self, frames: &[FrameRef], device: &Device) -> Result<TrainBatch> {
        let images = self.images(frames)?;
        let host: Vec<Frame<'_>> = frames
            .iter()
            .zip(&images)
            .map(|(f, img)| Frame {
                images: img,
                state: &self.dataset.episodes[f.episode].states[f.t],
                instruction: &self.dataset.episodes[f.episode].instruction,
            })
            .collect();
        let obs = build_observation(&host, &self.tokenizer, &self.norm.state, device)?;
        let actions: Vec<f32> = frames.iter().flat_map(|&f| self.action_chunk(f)).collect();
        let actions = Tensor::from_data(
            TensorData::new(
                actions,
                [frames.len(), self.chunk, self.dataset.action_dim()],
            ),
            device,
        );
        Ok(TrainBatch {
            obs,
            actions,
            frames: frames.to_vec(),
        })
    }

    /// `(episode seed, t)` of frames, for error messages.
    pub fn describe(&self, frames: &[FrameRef]) -> String {
        frames
            .iter()
            .map(|f| format!("({}, {})", self.dataset.episodes[f.episode].seed, f.t))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_task_instruction_leaves_the_vocabulary_unchanged_and_a_foreign_one_extends_it() {
        let base = task_tokenizer(16);
        for task in TaskName::ALL {
            let instruction = actgaze_sim::tasks::instruction(task);
            assert_eq!(dataset_tokenizer(16, &[instruction]), base, "{task}");
        }
        let foreign = dataset_tokenizer(16, &["push the red square onto the green target"]);
        // "push", "red", "square", "green" and "target" are new ("the" and "onto" are not).
        assert_eq!(foreign.vocab_size(), base.vocab_size() + 5);
        // Every instruction of a dataset of several tasks is in the vocabulary.
        let two = dataset_tokenizer(
            16,
            &[
                "push the red square onto the green target",
                "stack the blue cube",
            ],
        );
        // "stack", "blue" and "cube" are new as well.
        assert_eq!(two.vocab_size(), base.vocab_size() + 8);
        for word in ["push", "stack", "cube"] {
            assert_ne!(two.id(word), Tokenizer::UNK, "{word}");
        }
    }
}
