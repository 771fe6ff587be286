//! Evaluation of ActGaze: `S_GT` over held-out expert frames for base attention, gaze head and
//! refined attention; closed-loop success on paired seeds with Wilson intervals and McNemar
//! tests; reports (`report.md`, `report.json`) and PNG heatmap overlays.
//!
//! Architecture invariant: imports policy, gaze, sim and core, never train or xtask; it reads
//! run directories through `actgaze_core::run`. (Implemented in the evaluation issue.)
