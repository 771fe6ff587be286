//! `teacher.json`: the teacher's ceiling of a run, measured after Stage II on held-out S_GT
//! frames (`actgaze_train::teacher`) and read by the report (`s_gt.teacher_dense`,
//! `s_gt.teacher_sampled`).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::Condition;
use crate::config::RelevanceEstimator;

/// The file in the run directory.
pub const TEACHER_FILE: &str = "teacher.json";

/// The measurements of `actgaze_train::teacher::measure`, as `teacher.json` holds them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TeacherCeiling {
    /// The condition the frames were rendered under.
    pub condition: Condition,
    /// Frames measured (a subset of the report's S_GT frames, spread evenly over them).
    pub frames: usize,
    /// S_GT of the uniform map on these frames.
    pub chance: f64,
    /// S_GT of the dense teacher map `w * q` under `[gaze] estimator`.
    pub dense: f64,
    /// The dense within-view maps under uniform camera weights.
    pub dense_within_view: f64,
    /// The dense camera weights with a uniform map inside each view.
    pub dense_camera: f64,
    /// `dense` under each estimator (`loss_difference`, `prediction_change`).
    pub dense_by_estimator: std::collections::BTreeMap<String, f64>,
    /// S_GT of Stage II's sampled targets (`K` blocks per view, `M` draws).
    pub sampled: f64,
    /// Share of views with relevant patches whose sampled blocks held a relevant block.
    pub sampled_holds_relevant: f64,
    /// Correlation of the dense block responses of two independent half estimates.
    pub split_half: f64,
    /// The estimator behind `dense`, `sampled` and `split_half`.
    pub estimator: RelevanceEstimator,
    /// Candidates per view (dense) and sampled per view (`K`), and draws per estimate (`M`).
    pub candidates: usize,
    /// `K`.
    pub k: usize,
    /// `M`.
    pub draws: usize,
    /// Wall time of the measurement, seconds.
    pub wall_s: f64,
}

impl TeacherCeiling {
    /// Reads `teacher.json` of `run_dir`, `None` when there is none.
    ///
    /// # Errors
    /// A file that exists but does not parse, naming it.
    pub fn read(run_dir: &Path) -> crate::Result<Option<Self>> {
        let path = run_dir.join(TEACHER_FILE);
        if !path.is_file() {
            return Ok(None);
        }
        crate::run::read_json(&path).map(Some)
    }
}
