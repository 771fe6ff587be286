//! `S_GT` (eq. 5 of the paper) over frames of held-out expert episodes, for the
//! base policy's attention, the gaze head and the refined policy's attention, with the uniform
//! chance level beside them.
//!
//! Frames: `per_episode` frames spread evenly over each held-out expert episode (so every phase
//! is represented), recorded with seeds from the evaluation range, never a demonstration, and
//! rendered under the report's visual condition: the same expert episodes and ground-truth
//! boxes under every condition (distractors never count as relevant), only the images differ
//! ([`actgaze_sim::dataset::record_episode_under`]). The simulator gives exact ground truth on
//! every frame. A frame whose mask is empty in every view
//! (nothing relevant visible anywhere) carries no information about where a map should be and
//! is left out; the count is reported.

use actgaze_core::config::SimConfig;
use actgaze_core::sgt::{chance_level, frame_alignment, s_gt};
use actgaze_core::{Condition, MultiViewImage, NormStats, PatchGrid, TaskName};
use actgaze_gaze::{GazeHead, GazeInput};
use actgaze_policy::{Frame, PolicyNet, Tokenizer, build_observation, sample_noise};
use actgaze_sim::Phase;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use crate::error::Result;

/// One evaluation frame with its ground truth.
#[derive(Debug, Clone)]
pub struct SgtFrame {
    /// Seed of the held-out expert episode.
    pub seed: u64,
    /// Step within it.
    pub t: usize,
    /// Task phase.
    pub phase: Phase,
    /// The three views.
    pub images: MultiViewImage,
    /// Robot state.
    pub state: Vec<f32>,
    /// Instruction.
    pub instruction: String,
    /// Relevant patches `[views * 256]` (box covers >= 25% of the patch, or holds its centre).
    pub mask: Vec<bool>,
}

/// Records `seeds.len()` held-out expert episodes rendered under `condition` and takes
/// `per_episode` frames spread evenly over each; frames whose mask is empty everywhere are
/// dropped. The frames and masks are the same under every condition; the images are the
/// condition's.
///
/// # Errors
/// Simulator errors.
pub fn sgt_frames(
    task: TaskName,
    condition: Condition,
    sim: &SimConfig,
    seeds: &[u64],
    per_episode: usize,
) -> Result<Vec<SgtFrame>> {
    let grid = PatchGrid::new(sim.image_side)?;
    let instruction = actgaze_sim::tasks::instruction(task).to_string();
    let mut frames = Vec::new();
    for &seed in seeds {
        let ep = actgaze_sim::dataset::record_episode_under(task, condition, seed, sim);
        for (t, mask) in ep.sgt_frames(per_episode, grid) {
            frames.push(SgtFrame {
                seed,
                t,
                phase: ep.phases[t],
                images: ep.frame_image(t, sim.image_side)?,
                state: ep.states[t].to_vec(),
                instruction: instruction.clone(),
                mask,
            });
        }
    }
    Ok(frames)
}

/// What a policy needs to read frames: its tokenizer and statistics.
pub struct Reader<'a> {
    /// Tokenizer.
    pub tokenizer: &'a Tokenizer,
    /// Normalization statistics.
    pub norm: &'a NormStats,
    /// Device.
    pub device: &'a Device,
}

impl Reader<'_> {
    /// The batch observation of `frames`.
    ///
    /// # Errors
    /// Policy shape errors.
    pub fn observe(&self, frames: &[SgtFrame]) -> Result<actgaze_policy::Observation> {
        let host: Vec<Frame<'_>> = frames
            .iter()
            .map(|f| Frame {
                images: &f.images,
                state: &f.state,
                instruction: &f.instruction,
            })
            .collect();
        Ok(build_observation(
            &host,
            self.tokenizer,
            &self.norm.state,
            self.device,
        )?)
    }
}

const CHUNK: usize = 16;

fn to_rows(t: Tensor<2>) -> Vec<Vec<f32>> {
    let [_, n] = t.dims();
    t.try_into_vec_as::<f32>()
        .expect("f32 map")
        .chunks(n)
        .map(<[f32]>::to_vec)
        .collect()
}

/// The policy's `alpha` on each frame, averaged over the denoising steps of sampling with a
/// fixed noise seed.
///
/// # Errors
/// Policy errors.
pub fn attention_maps(
    net: &PolicyNet,
    reader: &Reader<'_>,
    frames: &[SgtFrame],
    seed: u64,
) -> Result<Vec<Vec<f32>>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut maps = Vec::with_capacity(frames.len());
    for group in frames.chunks(CHUNK) {
        let obs = reader.observe(group)?;
        let (b, h, a) = (group.len(), net.chunk(), net.action_dim());
        let noise = Tensor::<3>::from_data(
            TensorData::new(sample_noise(b * h * a, &mut rng), [b, h, a]),
            reader.device,
        );
        maps.extend(to_rows(net.sample(&obs, noise)?.alpha));
    }
    Ok(maps)
}

/// The gaze head's map `g_hat` on each frame, from the frozen Stage I policy's vision tokens and
/// context.
///
/// # Errors
/// Policy and gaze errors.
pub fn gaze_maps(
    head: &GazeHead,
    frozen: &PolicyNet,
    reader: &Reader<'_>,
    frames: &[SgtFrame],
) -> Result<Vec<Vec<f32>>> {
    let mut maps = Vec::with_capacity(frames.len());
    for group in frames.chunks(CHUNK) {
        let obs = reader.observe(group)?;
        let tokens = frozen.encode_vision(obs.images.clone())?;
        let context = frozen
            .prefix_from_tokens(&obs.with_tokens(tokens.clone()))?
            .context();
        maps.extend(to_rows(
            head.forward(GazeInput::new(tokens, context))?.g_hat,
        ));
    }
    Ok(maps)
}

/// Per-frame alignment of every map, saved so every S_GT can be recomputed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SgtRecord {
    /// Episode seed.
    pub seed: u64,
    /// Step.
    pub t: usize,
    /// Phase.
    pub phase: Phase,
    /// Relevant patches in the frame.
    pub relevant_patches: usize,
    /// Total patches (`views * 256`).
    pub patches: usize,
    /// `sum_p z_p m_p` per method (`base_attention`, `gaze_head`, `refined_attention`, ...).
    pub alignment: std::collections::BTreeMap<String, f32>,
}

/// S_GT of every method over the frames, and the chance level.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SgtScores {
    /// S_GT per method.
    pub methods: std::collections::BTreeMap<String, f32>,
    /// S_GT of the uniform map.
    pub chance: f32,
    /// Frames scored.
    pub frames: usize,
}

/// Scores every method's maps against the frames' masks.
///
/// # Errors
/// Shape errors when a method's maps do not match the frames.
pub fn score(
    frames: &[SgtFrame],
    methods: &[(&str, Vec<Vec<f32>>)],
) -> Result<(SgtScores, Vec<SgtRecord>)> {
    let masks: Vec<&[bool]> = frames.iter().map(|f| f.mask.as_slice()).collect();
    let mut scores = std::collections::BTreeMap::new();
    for (name, maps) in methods {
        scores.insert(name.to_string(), s_gt(maps, &masks)?);
    }
    let mut records = Vec::with_capacity(frames.len());
    for (i, f) in frames.iter().enumerate() {
        let mut alignment = std::collections::BTreeMap::new();
        for (name, maps) in methods {
            alignment.insert(name.to_string(), frame_alignment(&maps[i], &f.mask)?);
        }
        records.push(SgtRecord {
            seed: f.seed,
            t: f.t,
            phase: f.phase,
            relevant_patches: f.mask.iter().filter(|&&m| m).count(),
            patches: f.mask.len(),
            alignment,
        });
    }
    Ok((
        SgtScores {
            methods: scores,
            chance: chance_level(&masks)?,
            frames: frames.len(),
        },
        records,
    ))
}

/// Recomputes S_GT per method and the chance level from saved per-frame records.
pub fn recompute(records: &[SgtRecord]) -> SgtScores {
    let n = records.len().max(1) as f64;
    let mut sums: std::collections::BTreeMap<String, f64> = Default::default();
    let mut chance = 0.0f64;
    for r in records {
        for (k, v) in &r.alignment {
            *sums.entry(k.clone()).or_default() += *v as f64;
        }
        chance += r.relevant_patches as f64 / r.patches.max(1) as f64;
    }
    SgtScores {
        methods: sums.into_iter().map(|(k, v)| (k, (v / n) as f32)).collect(),
        chance: (chance / n) as f32,
        frames: records.len(),
    }
}
