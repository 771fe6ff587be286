//! `explain`: the counterfactual relevance of a LeRobot ACT policy on frames of a LeRobot v3.0
//! dataset ([`actgaze_act::explain::explain_frame`]), beside the policy's own attention: one
//! heatmap sheet per frame and `explain.json` with every number.

use std::path::{Path, PathBuf};
use std::time::Instant;

use actgaze_act::ActPolicy;
use actgaze_act::explain::{
    BLOCKS, Estimator, ExplainOptions, Frame, FrameRelevance, explain_frame, upsample_to_patches,
};
use actgaze_core::sgt::{MIN_PATCH_COVERAGE, boxes_to_patch_mask, frame_alignment};
use actgaze_core::{MultiViewImage, NormKind, PATCHES_PER_VIEW, PatchGrid, TaskName};
use actgaze_lerobot::{Info, ReadConfig, read_dataset};
use actgaze_sim::observation::VIEWS;
use anyhow::{Context, bail};
use clap::{Args, ValueEnum};
use serde::Serialize;

/// The response `explain` measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum EstimatorArg {
    /// `||chunk(variant) - chunk(clean)||^2`, normalized actions.
    PredictionChange,
    /// `L1(variant) - L1(clean)` against the dataset's action chunk.
    LossDifference,
}

impl From<EstimatorArg> for Estimator {
    fn from(arg: EstimatorArg) -> Self {
        match arg {
            EstimatorArg::PredictionChange => Estimator::PredictionChange,
            EstimatorArg::LossDifference => Estimator::LossDifference,
        }
    }
}

/// Options of `explain`.
#[derive(Debug, Args)]
pub struct ExplainArgs {
    /// The policy: a LeRobot `pretrained_model/` directory (or one holding it).
    #[arg(long)]
    pub policy: PathBuf,
    /// The LeRobot v3.0 dataset (cameras matched by the policy's `input_features` names).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Frames to explain, spread evenly over the dataset.
    #[arg(long, default_value_t = 8)]
    pub frames: usize,
    /// The response.
    #[arg(long, value_enum, default_value = "prediction-change")]
    pub estimator: EstimatorArg,
    /// Output directory: `frame-NNNNN.png/.svg` and `explain.json`.
    #[arg(long)]
    pub out: PathBuf,
}

/// One frame explained, before anything is written.
struct Explained {
    /// Global frame index in the dataset, its episode and its index there.
    index: usize,
    episode: usize,
    frame_index: usize,
    frame: Frame,
    relevance: FrameRelevance,
    /// The ground-truth patch mask over the views (all false without boxes).
    mask: Vec<bool>,
}

/// One explained frame in `explain.json`.
#[derive(Debug, Serialize)]
struct FrameOut {
    /// Global frame index in the dataset.
    index: usize,
    episode: usize,
    frame: usize,
    #[serde(flatten)]
    relevance: FrameRelevance,
    /// S_GT of the relevance map and of the upsampled attention, with ground-truth boxes.
    s_gt_relevance: Option<f32>,
    s_gt_attention: Option<f32>,
}

/// `explain.json`.
#[derive(Debug, Serialize)]
struct ExplainOut {
    policy: PathBuf,
    dataset: PathBuf,
    estimator: Estimator,
    cameras: Vec<String>,
    frames: Vec<FrameOut>,
    forward_frames_per_second: f64,
    relevance_frames_per_second: f64,
    s_gt_relevance: Option<f32>,
    s_gt_attention: Option<f32>,
    seconds: f64,
}

/// `n` indices spread evenly over `0..total` (all of them when `n >= total`).
fn spread(total: usize, n: usize) -> Vec<usize> {
    if n >= total {
        return (0..total).collect();
    }
    if n == 1 {
        return vec![0];
    }
    (0..n).map(|i| i * (total - 1) / (n - 1)).collect()
}

/// The policy's cameras and their common side, checked against the dataset's `info.json`.
fn cameras(policy: &ActPolicy, dataset: &Path) -> anyhow::Result<(Vec<String>, usize)> {
    let cams = policy.config.cameras();
    let info_path = dataset.join(actgaze_lerobot::INFO_PATH);
    let info = Info::read(&info_path)?;
    if cams.is_empty() || cams.len() > VIEWS {
        bail!(
            "{}: the policy has {} cameras; explain reads 1 to {VIEWS}",
            policy_config(policy),
            cams.len()
        );
    }
    let side = cams[0].1[0];
    for (name, [h, w]) in &cams {
        let f = info.feature(name).with_context(|| {
            format!("the policy's camera `{name}` is not a feature of the dataset")
        })?;
        if f.dtype != "image" && f.dtype != "video" {
            bail!(
                "{}: features.{name}.dtype is `{}`, not image or video",
                info_path.display(),
                f.dtype
            );
        }
        if h != w || *h != side || !side.is_multiple_of(actgaze_core::GRID) {
            bail!(
                "{}: input_features.{name} is {h}x{w}; explain needs square views of one side, \
                 a multiple of {}",
                policy_config(policy),
                actgaze_core::GRID
            );
        }
        if f.shape.len() != 3 || f.shape[0] != *h || f.shape[1] != *w {
            bail!(
                "{}: features.{name}.shape is {:?}; the policy takes {h}x{w}",
                info_path.display(),
                f.shape
            );
        }
    }
    Ok((cams.into_iter().map(|(n, _)| n).collect(), side))
}

fn policy_config(policy: &ActPolicy) -> String {
    format!(
        "the policy's config.json ({} cameras)",
        policy.config.cameras().len()
    )
}

/// Frame `t` of `episode` as the explainer takes it: the policy's cameras, raw state, the
/// action chunk from `t` (past the episode's end: the last action, padded).
fn frame_of(
    ep: &actgaze_sim::EpisodeRecord,
    t: usize,
    cams: usize,
    side: usize,
    chunk: usize,
) -> anyhow::Result<Frame> {
    let plane = 3 * side * side;
    let images = (0..cams)
        .map(|v| {
            let o = (t * VIEWS + v) * plane;
            ep.images[o..o + plane]
                .iter()
                .map(|b| f32::from(*b) / 255.0)
                .collect()
        })
        .collect();
    let state = ep.states.get(t).context("state row")?.to_vec();
    let last = ep.actions.len().saturating_sub(1);
    let mut target = Vec::new();
    let mut is_pad = Vec::with_capacity(chunk);
    for k in 0..chunk {
        let row = ep.actions.get((t + k).min(last)).context("action row")?;
        target.extend_from_slice(row);
        is_pad.push(t + k > last);
    }
    Ok(Frame {
        images,
        state: Some(state),
        env_state: None,
        target: Some(target),
        is_pad: Some(is_pad),
    })
}

impl ExplainArgs {
    /// `explain`.
    ///
    /// # Errors
    /// A bad policy or dataset (naming the file or field), `--frames 0`, write errors.
    pub fn run(self) -> anyhow::Result<()> {
        if self.frames == 0 {
            bail!("--frames must be at least 1");
        }
        let start = Instant::now();
        let device = burn::tensor::Device::flex();
        let policy = ActPolicy::load(&self.policy, &device)
            .with_context(|| format!("loading the policy {}", self.policy.display()))?;
        if policy.config.env_state().is_some() {
            bail!(
                "{}: explain does not feed an environment state",
                policy_config(&policy)
            );
        }
        let (names, side) = cameras(&policy, &self.dataset)?;
        let mut read_cams: [String; VIEWS] = std::array::from_fn(|_| names[0].clone());
        read_cams[..names.len()].clone_from_slice(&names);
        let sim = actgaze_core::config::SimConfig::default();
        let cfg = ReadConfig {
            cameras: read_cams,
            image_side: side,
            state_key: policy
                .config
                .state()
                .map_or_else(|| "observation.state".into(), |s| s.0),
            action_key: policy.config.action().0,
            ..ReadConfig::actgaze(&sim, TaskName::Straw, NormKind::ZScore)
        };
        let data = read_dataset(&self.dataset, &cfg)
            .with_context(|| format!("reading the dataset {}", self.dataset.display()))?;
        // Every frame is explained before anything is written: a frame that fails leaves an
        // earlier run's sheets and explain.json as they were.
        let explained = self.explain_all(&policy, &data, &names, side)?;
        std::fs::create_dir_all(&self.out)
            .with_context(|| format!("creating {}", self.out.display()))?;
        // A stale explain.json must not sit beside this run's sheets if writing them fails.
        let report = self.out.join("explain.json");
        if report.exists() {
            std::fs::remove_file(&report)
                .with_context(|| format!("removing the old {}", report.display()))?;
        }
        let frames = explained
            .into_iter()
            .map(|x| self.write_frame(x, &names, side, data.has_gt_boxes))
            .collect::<anyhow::Result<Vec<_>>>()?;
        self.write_report(names, frames, start.elapsed().as_secs_f64())
    }

    fn explain_all(
        &self,
        policy: &ActPolicy,
        data: &actgaze_lerobot::LeRobotData,
        names: &[String],
        side: usize,
    ) -> anyhow::Result<Vec<Explained>> {
        let episodes = &data.dataset.episodes;
        let lengths: Vec<usize> = episodes.iter().map(|e| e.states.len()).collect();
        let total: usize = lengths.iter().sum();
        if total == 0 {
            bail!("{}: the dataset has no frames", self.dataset.display());
        }
        let opts = ExplainOptions {
            estimator: self.estimator.into(),
            ..ExplainOptions::default()
        };
        let grid = PatchGrid::new(side)?;
        let mut out = Vec::new();
        for index in spread(total, self.frames) {
            let (mut e, mut t) = (0, index);
            while t >= lengths[e] {
                t -= lengths[e];
                e += 1;
            }
            let ep = &episodes[e];
            let frame = frame_of(ep, t, names.len(), side, policy.config.chunk_size)?;
            let rel = explain_frame(policy, &frame, &opts)
                .with_context(|| format!("frame {index} (episode {e}, frame {t})"))?;
            let mask: Vec<bool> = if data.has_gt_boxes {
                (0..names.len())
                    .flat_map(|v| boxes_to_patch_mask(&ep.gt_boxes[t][v], grid, MIN_PATCH_COVERAGE))
                    .collect()
            } else {
                vec![false; names.len() * PATCHES_PER_VIEW]
            };
            out.push(Explained {
                index,
                episode: e,
                frame_index: t,
                frame,
                relevance: rel,
                mask,
            });
        }
        Ok(out)
    }

    /// The frame's sheet, and its record with S_GT of both maps when `gt`.
    fn write_frame(
        &self,
        explained: Explained,
        names: &[String],
        side: usize,
        gt: bool,
    ) -> anyhow::Result<FrameOut> {
        let Explained {
            index,
            episode,
            frame_index,
            frame,
            relevance: rel,
            mask,
        } = explained;
        let mask = &mask[..];
        let relevance: Vec<f32> = rel.relevance.concat();
        let mut attention: Vec<f32> = rel
            .attention
            .iter()
            .zip(&rel.feature_grids)
            .flat_map(|(a, g)| upsample_to_patches(a, *g))
            .collect();
        let mass: f32 = attention.iter().sum();
        if mass > 0.0 {
            attention.iter_mut().for_each(|v| *v /= mass);
        }
        let image = MultiViewImage::from_vec(names.len(), side, frame.images.concat())?;
        let labels = ["relevance w*q", "ACT attention"];
        let cams: Vec<&str> = names.iter().map(String::as_str).collect();
        actgaze_eval::heatmap::write_sheet(
            &self.out,
            &format!("frame-{index:05}"),
            &image,
            mask,
            &[(labels[0], &relevance), (labels[1], &attention)],
            &labels,
            &cams,
            &format!("frame {index}: counterfactual relevance and ACT attention"),
        )?;
        let (s_gt_relevance, s_gt_attention) = if gt {
            (
                Some(frame_alignment(&relevance, mask)?),
                Some(frame_alignment(&attention, mask)?),
            )
        } else {
            (None, None)
        };
        Ok(FrameOut {
            index,
            episode,
            frame: frame_index,
            relevance: rel,
            s_gt_relevance,
            s_gt_attention,
        })
    }

    fn write_report(
        &self,
        cameras: Vec<String>,
        frames: Vec<FrameOut>,
        seconds: f64,
    ) -> anyhow::Result<()> {
        let n = frames.len() as f64;
        let fwd: f64 = frames.iter().map(|f| f.relevance.forward_seconds).sum();
        let rel: f64 = frames.iter().map(|f| f.relevance.relevance_seconds).sum();
        // S_GT over the frames: the mean of the per-frame alignments (eq. of `s_gt`).
        let mean = |pick: fn(&FrameOut) -> Option<f32>| -> Option<f32> {
            let v: Option<Vec<f32>> = frames.iter().map(pick).collect();
            v.filter(|v| !v.is_empty())
                .map(|v| (v.iter().map(|x| f64::from(*x)).sum::<f64>() / v.len() as f64) as f32)
        };
        let report = ExplainOut {
            policy: self.policy.clone(),
            dataset: self.dataset.clone(),
            estimator: self.estimator.into(),
            s_gt_relevance: mean(|f| f.s_gt_relevance),
            s_gt_attention: mean(|f| f.s_gt_attention),
            cameras,
            forward_frames_per_second: n / fwd.max(1e-12),
            relevance_frames_per_second: n / rel.max(1e-12),
            frames,
            seconds,
        };
        let text = serde_json::to_string_pretty(&report)?;
        let path = self.out.join("explain.json");
        actgaze_core::run::atomic_write(&path, text.as_bytes())?;
        println!(
            "explained {} frames of {} ({} variants a frame): forward {:.2} frames/s, relevance {:.2} frames/s; wrote {}",
            report.frames.len(),
            self.dataset.display(),
            1 + report.cameras.len() * (1 + BLOCKS * BLOCKS),
            report.forward_frames_per_second,
            report.relevance_frames_per_second,
            path.display()
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::spread;

    #[test]
    fn frames_spread_evenly() {
        assert_eq!(spread(10, 3), vec![0, 4, 9]);
        assert_eq!(spread(3, 8), vec![0, 1, 2]);
        assert_eq!(spread(5, 1), vec![0]);
    }
}
