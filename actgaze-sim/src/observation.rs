//! What a policy sees at one step ([`Observation`]) and the task phases ([`Phase`]).

use actgaze_core::{MultiViewImage, PixelBox};

/// Robot state: `[x, y, z, yaw, opening]` of the gripper (metres, radians, opening in [0, 1]).
pub const STATE_DIM: usize = 5;
/// One action: `[dx, dy, dz, dyaw, grip]`, end-effector deltas in the world frame for one control
/// step (metres, radians) plus the commanded gripper opening in [0, 1] (0 = close).
pub const ACTION_DIM: usize = 5;
/// Names of the state dimensions.
pub const STATE_NAMES: [&str; STATE_DIM] = ["x", "y", "z", "yaw", "opening"];
/// Names of the action dimensions.
pub const ACTION_NAMES: [&str; ACTION_DIM] = ["dx", "dy", "dz", "dyaw", "grip"];
/// The camera views, in the fixed order of every image `[views, ...]`.
pub const CAMERA_NAMES: [&str; 3] = ["head", "wrist_left", "wrist_right"];
/// Number of camera views.
pub const VIEWS: usize = CAMERA_NAMES.len();
/// Largest translation per step on each axis, metres (actions are clipped to it).
pub const MAX_STEP_XYZ: f32 = 0.025;
/// Largest rotation per step, radians.
pub const MAX_STEP_YAW: f32 = 0.2;
/// Largest number of ground-truth boxes per view and step.
pub const MAX_BOXES: usize = 2;

/// The phases of every task, in order.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Moving to the object.
    Approach,
    /// At the grasp pose, closing the fingers.
    Grasp,
    /// Holding the object and raising it off its start.
    Lift,
    /// Carrying the object towards the target.
    Transport,
    /// Above the target: aligning the tip with the opening and descending to contact.
    Align,
    /// Engaged in the opening: pushing home.
    Insert,
}

impl Phase {
    /// All phases in order.
    pub const ALL: [Phase; 6] = [
        Phase::Approach,
        Phase::Grasp,
        Phase::Lift,
        Phase::Transport,
        Phase::Align,
        Phase::Insert,
    ];

    /// The lowercase name.
    pub fn as_str(self) -> &'static str {
        match self {
            Phase::Approach => "approach",
            Phase::Grasp => "grasp",
            Phase::Lift => "lift",
            Phase::Transport => "transport",
            Phase::Align => "align",
            Phase::Insert => "insert",
        }
    }

    /// The phase's index in [`Phase::ALL`] (its code in dataset shards).
    pub fn index(self) -> u8 {
        self as u8
    }

    /// The phase with code `i`, if any.
    pub fn from_index(i: u8) -> Option<Phase> {
        Phase::ALL.get(i as usize).copied()
    }

    /// Whether the object is being acquired (approach, grasp, lift): the relevant region is the
    /// grasp region; otherwise it is the target (and, while aligning and inserting, the tip).
    pub fn is_acquiring(self) -> bool {
        matches!(self, Phase::Approach | Phase::Grasp | Phase::Lift)
    }
}

impl std::fmt::Display for Phase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// What a policy sees at one step, in the dataset's layout.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// The three views, `[views = 3, 3, side, side]`, f32 in [0, 1], quantized to 1/255 exactly
    /// as stored in datasets.
    pub images: MultiViewImage,
    /// Robot state `[STATE_DIM]`: `[x, y, z, yaw, opening]`.
    pub state: [f32; STATE_DIM],
    /// The task's language instruction.
    pub instruction: String,
    /// The current phase (from privileged state; for ground truth and analysis, not an input).
    pub phase: Phase,
    /// Ground-truth relevance boxes per view, in pixel coordinates of that view; empty where no
    /// relevant region is visible.
    pub gt_boxes: [Vec<PixelBox>; VIEWS],
}

/// Converts stored bytes `[views, 3, side, side]` into a [`MultiViewImage`] (`v / 255`).
///
/// # Errors
/// [`actgaze_core::CoreError`] for a bad side or length.
pub fn image_from_bytes(bytes: &[u8], side: usize) -> actgaze_core::Result<MultiViewImage> {
    MultiViewImage::from_vec(
        VIEWS,
        side,
        bytes.iter().map(|&b| b as f32 * (1.0 / 255.0)).collect(),
    )
}
