//! The report of a run trained on a foreign LeRobot dataset (`data.source`), where neither
//! closed-loop success (it needs the simulator) nor S_GT (it needs ground-truth boxes) can be
//! measured: the held-out validation action loss of Stage I, the base continuation and the
//! refined policy, and the gaze and attention heatmaps of held-out frames.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use actgaze_core::config::Kernels;
use actgaze_core::run::{RunLayout, write_json};
use actgaze_gaze::load_gaze_head;
use actgaze_policy::load_checkpoint;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::error::{EvalError, Result};
use crate::heatmap::write_sheet;
use crate::markdown::Table;
use crate::sgt::{Reader, SgtFrame, attention_maps, gaze_maps};

/// `report-dataset.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetReport {
    /// The dataset directory.
    pub dataset: String,
    /// Its episodes and frames.
    pub episodes: usize,
    /// Frames over all episodes.
    pub frames: usize,
    /// Held-out validation frames the losses average over.
    pub val_frames: usize,
    /// Mean held-out validation action loss per checkpoint (`stage1`, `base`, `stage3`),
    /// under one fixed `(t, noise)` draw, so the values compare.
    pub val_loss: BTreeMap<String, f64>,
    /// `refined - base` validation action loss (negative: ActGaze predicts the held-out
    /// actions better).
    pub actgaze_minus_base: Option<f64>,
    /// Why S_GT is not reported.
    pub s_gt: String,
    /// Why closed-loop success is not reported.
    pub success: String,
    /// The labelled heatmap sheets written (`.svg`, relative to the run directory): the frame
    /// underneath, a row per map, a column per camera named by its dataset feature, the colour
    /// bar. Beside each, the bare overlay as `.png`.
    pub heatmaps: Vec<String>,
}

/// What [`write_dataset_report`] takes besides the run.
#[derive(Debug, Clone)]
pub struct DatasetReportInput {
    /// The dataset directory.
    pub dataset: PathBuf,
    /// Episodes.
    pub episodes: usize,
    /// Frames.
    pub frames: usize,
    /// Validation frames behind the losses.
    pub val_frames: usize,
    /// `(checkpoint, loss)`.
    pub val_loss: Vec<(String, f64)>,
    /// Held-out frames to draw heatmaps of (their masks are empty: no ground truth).
    pub heatmap_frames: Vec<SgtFrame>,
    /// The column label of each of the model's views, e.g. `head: observation.images.cam_high`.
    pub cameras: Vec<String>,
    /// The kernels the networks run on (the run config's `kernels`).
    pub kernels: Kernels,
}

/// Draws the heatmaps of `input.heatmap_frames` (base attention, gaze head on Stage I, refined
/// attention) and writes `<stem>.json`, `<stem>.md` and `<stem>-heatmaps/` into `run_dir`.
///
/// A failed report leaves nothing behind: the empty `<stem>-heatmaps/` that
/// [`crate::report::free_stem`] reserved is removed again.
///
/// # Errors
/// [`EvalError::Run`] when a checkpoint is missing; checkpoint, policy and I/O errors.
pub fn write_dataset_report(
    run_dir: &Path,
    stem: &str,
    input: &DatasetReportInput,
    device: &Device,
) -> Result<(DatasetReport, PathBuf)> {
    write_into(run_dir, stem, input, device)
        .inspect_err(|_| crate::report::release_stem(run_dir, stem))
}

/// The body of [`write_dataset_report`].
fn write_into(
    run_dir: &Path,
    stem: &str,
    input: &DatasetReportInput,
    device: &Device,
) -> Result<(DatasetReport, PathBuf)> {
    let run = RunLayout::new(run_dir);
    for name in ["stage1", "gaze", "base", "stage3"] {
        if !run.checkpoint_meta(name).is_file() {
            return Err(EvalError::Run {
                path: run_dir.to_path_buf(),
                reason: format!("holds no `{name}` checkpoint: train first"),
            });
        }
    }
    let load = |name: &str| {
        load_checkpoint(&run.checkpoint(name), &run.checkpoint_meta(name), device)
            .map(|(net, meta)| (net.with_kernels(input.kernels), meta))
    };
    let (base, meta) = load("base")?;
    let reader = Reader {
        tokenizer: &meta.tokenizer,
        norm: &meta.norm,
        device,
    };
    let frames = &input.heatmap_frames;
    let (head, _) = load_gaze_head(
        &run.checkpoint("gaze"),
        &run.checkpoint_meta("gaze"),
        device,
    )?;
    let seed = 0;
    let maps: Vec<(&str, Vec<Vec<f32>>)> = vec![
        (
            "base attention",
            attention_maps(&base, &reader, frames, seed)?,
        ),
        (
            "gaze head",
            gaze_maps(&head, &load("stage1")?.0, &reader, frames)?,
        ),
        (
            "ActGaze attention",
            attention_maps(&load("stage3")?.0, &reader, frames, seed)?,
        ),
    ];
    let heat_dir = run_dir.join(format!("{stem}-heatmaps"));
    let mut heatmaps = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        let rows: Vec<(&str, &[f32])> = maps.iter().map(|(n, m)| (*n, m[i].as_slice())).collect();
        let labels: Vec<&str> = maps.iter().map(|(n, _)| *n).collect();
        let name = format!("episode{}-t{:03}", f.seed, f.t);
        let title = format!(
            "held-out frame: episode {}, step {} (no ground truth)",
            f.seed, f.t
        );
        let cameras: Vec<&str> = input.cameras.iter().map(String::as_str).collect();
        write_sheet(
            &heat_dir, &name, &f.images, &f.mask, &rows, &labels, &cameras, &title,
        )?;
        heatmaps.push(format!("{stem}-heatmaps/{name}.svg"));
    }
    let val_loss: BTreeMap<String, f64> = input.val_loss.iter().cloned().collect();
    let actgaze_minus_base = match (val_loss.get("stage3"), val_loss.get("base")) {
        (Some(r), Some(b)) => Some(r - b),
        _ => None,
    };
    let report = DatasetReport {
        dataset: input.dataset.display().to_string(),
        episodes: input.episodes,
        frames: input.frames,
        val_frames: input.val_frames,
        val_loss,
        actgaze_minus_base,
        s_gt: "unavailable: the dataset has no ground-truth relevance boxes".into(),
        success: "unavailable: closed-loop success needs the simulator; the held-out validation \
                  action loss stands in for it"
            .into(),
        heatmaps,
    };
    let path = run_dir.join(format!("{stem}.json"));
    write_json(&path, &report)?;
    actgaze_core::run::atomic_write(
        &run_dir.join(format!("{stem}.md")),
        to_markdown(&report).as_bytes(),
    )?;
    Ok((report, path))
}

/// The report as Markdown.
pub fn to_markdown(r: &DatasetReport) -> String {
    let mut s = format!(
        "# Report: LeRobot dataset {}\n\n{} episodes, {} frames; {} held-out validation frames.\n\n",
        r.dataset, r.episodes, r.frames, r.val_frames
    );
    let mut losses = Table::new(["checkpoint", "held-out validation action loss"]);
    for (name, label) in [
        ("stage1", "Stage I"),
        ("base", "base (Stage I continued)"),
        ("stage3", "ActGaze (Stage III)"),
    ] {
        if let Some(loss) = r.val_loss.get(name) {
            losses.row([label.to_string(), format!("{loss:.5}")]);
        }
    }
    s.push_str(&losses.to_string());
    if let Some(d) = r.actgaze_minus_base {
        s.push_str(&format!("\nActGaze - base: {d:+.5}\n"));
    }
    s.push_str(&format!(
        "\nS_GT: {}.\n\nSuccess: {}.\n\nHeatmaps of held-out frames (base attention, gaze head \
         and ActGaze attention per row, a camera per column, over the frame; the `.png` beside \
         each is the same overlay without labels):\n\n",
        r.s_gt, r.success
    ));
    for h in &r.heatmaps {
        s.push_str(&format!("![{h}]({h})\n\n"));
    }
    s
}
