//! Evaluation of ActGaze: `S_GT` over held-out expert frames for base attention, gaze head and
//! refined attention; closed-loop success on paired seeds with Wilson intervals and exact McNemar
//! tests; reports (`report.md`, `report.json`) with failure tables, PNG heatmap overlays and
//! SVG plots.
//!
//! - [`closed_loop`]: a policy drives the simulator over seeded episodes.
//! - [`success`]: every policy of a run on one seed list, with intervals and paired tests.
//! - [`stats`]: Wilson intervals, exact McNemar.
//! - [`sgt`]: S_GT of base attention, gaze head and refined attention on held-out frames.
//! - [`report`]: `report.json` / `report.md` / per-record files / `report-contact.svg`;
//!   [`heatmap`]: PNG overlays.
//! - [`failures`]: episodes per outcome and furthest phase, closest contact against the capture
//!   range (the report's failure table).
//! - [`dataset_report`]: the report of a run on a foreign LeRobot dataset (held-out
//!   validation action loss and heatmaps; no S_GT without ground truth, no success without the
//!   simulator).
//! - [`markdown`]: the reports' Markdown tables.
//! - [`plot`]: `loss-<stage>.svg` loss curves from a run's `metrics.jsonl`, and the contact plot.
//!
//! Architecture invariant: imports policy, gaze, sim and core, never train or xtask; it reads
//! run directories through `actgaze_core::run`.
//!
//! ```
//! use actgaze_eval::stats::{mcnemar_exact, wilson95};
//! let (lo, hi) = wilson95(18, 20);
//! assert!(lo < 0.9 && 0.9 < hi);
//! assert!(mcnemar_exact(1, 8) < 0.05);
//! ```

pub mod closed_loop;
pub mod dataset_report;
pub mod error;
pub mod failures;
pub mod heatmap;
pub mod markdown;
pub mod plot;
pub mod report;
pub mod reproduction;
pub mod sgt;
pub mod stats;
pub mod success;

pub use error::{EvalError, Result};
