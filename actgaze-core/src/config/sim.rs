//! The `[sim]` section: the simulated benchmark's rendering, control and condition settings.

use super::PerTask;
use serde::{Deserialize, Serialize};

use crate::TaskName;
use crate::error::{CoreError, Result};

/// The most distractors `[sim.scene]` may ask for.
pub const MAX_SCENE_DISTRACTORS: usize = 8;

/// Settings of the simulated benchmark (`actgaze-sim`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Side of every camera image in pixels; a positive multiple of 16.
    pub image_side: usize,
    /// Supersampling factor per axis for anti-aliasing (1 = none).
    pub supersample: usize,
    /// Control frequency in Hz (one action per control step).
    pub control_hz: f32,
    /// Step limit of an episode; an episode not finished by then is a timeout.
    pub max_steps: usize,
    /// Standard deviation of the scripted expert's injected position noise, in metres.
    pub expert_noise: f32,
    /// How precise the insertions must be: the tasks' capture ranges.
    pub difficulty: Difficulty,
    /// Off-centre touches of the target (each blocked, the part resting on the target's top)
    /// after which an episode fails as a jam.
    pub jam_touches: usize,
    /// Share of demonstrations whose expert first closes 1-2 cm off the grasp point, re-opens
    /// and re-approaches, in [0, 1].
    pub missed_grasp_demos: f32,
    /// Share of demonstrations whose expert first touches the target off-centre (blocked) and
    /// then corrects, in [0, 1].
    pub off_centre_touch_demos: f32,
    /// Strength of the evaluation-time visual conditions.
    pub conditions: ConditionStrengths,
    /// What every episode's scene holds besides the task (`[sim.scene]`): demonstrations,
    /// evaluation and S_GT frames alike.
    pub scene: SceneConfig,
}

/// `[sim.scene]`: what every episode's scene holds besides the task, in training and evaluation
/// alike (the `clutter` condition adds its distractors on top). Off by default; the presets turn
/// it on, so that the base policy has something to be distracted by.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SceneConfig {
    /// Most distractor objects per episode: each episode draws `0..=distractors` of them, of
    /// the task's own shapes and colours (cups and straws, plates with nipples, bricks, sockets
    /// and plugs), on the table around the target and away from the object's start. They are
    /// only seen: the task's dynamics and the expert never meet them, and they are never
    /// relevant (the ground-truth pass leaves them out).
    pub distractors: usize,
    /// A wood-grain table top and a striped backdrop instead of flat colours.
    pub textured: bool,
}

/// The capture ranges of the insertions: within them a compliant, chamfered insertion
/// self-centres; beyond them a touch is blocked.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "level", rename_all = "snake_case", deny_unknown_fields)]
pub enum Difficulty {
    /// Capture radius of `pixels` wrist-camera pixels at the target (measured while the tip
    /// hovers 12 mm above it), so it scales with `image_side`; the yaw capture range of the
    /// keyed parts is scaled by the same factor against the paper's. At the defaults (2.5 px
    /// for the round parts, 4 for the keyed ones: 5.4-5.7 mm at 64 px) the head camera's
    /// 8-12 mm pixel resolves about half a pixel of it and the wrist views matter.
    WristPixels {
        /// Capture radius in wrist pixels of the round parts, straw and hose (> 0).
        pixels: f32,
        /// Capture radius in wrist pixels of the keyed parts, LEGO and connector (> 0; default
        /// 4.0). Their targets sit closer to the wrist cameras (1.35-1.39 mm per wrist pixel
        /// against 2.19-2.27 mm), so 4.0 px gives them the round parts' 5.4-5.7 mm, and they
        /// must meet a yaw range as well.
        #[serde(default = "default_keyed_pixels")]
        keyed_pixels: f32,
        /// Per-task overrides of the capture radius and the grasp tolerances. Absent means the
        /// defaults' (straw 1 px, LEGO's yaw grasp tolerance 15 degrees), as for every other
        /// field; an empty `[sim.difficulty.tasks]` table means none.
        #[serde(default = "default_task_difficulties")]
        tasks: TaskDifficulties,
    },
    /// The paper's millimetre clearances (0.7-1.2 wrist pixels at 64 px): for larger views.
    Paper,
}

/// One task's own settings under `sim.difficulty.tasks`, each overriding the shared value.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TaskDifficulty {
    /// Capture radius in wrist pixels (> 0), instead of `pixels` or `keyed_pixels`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pixels: Option<f32>,
    /// Grasp tolerance in millimetres (> 0): the largest offset of the grasp point from the
    /// fingers' centre, along the gripper's x and y, at which closing grasps; the height
    /// tolerance scales with it. Absent means the default 6 mm (8 mm in height).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub grasp_mm: Option<f32>,
    /// Yaw grasp tolerance of a keyed part in degrees (> 0): the largest yaw offset from the
    /// jaws' at which closing grasps (and squares the part up). Absent means the default 23.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub grasp_yaw_deg: Option<f32>,
}

/// Per-task overrides (`sim.difficulty.tasks.<task>`).
pub type TaskDifficulties = PerTask<TaskDifficulty>;

/// The default capture radius of the keyed parts, in wrist pixels.
fn default_keyed_pixels() -> f32 {
    4.0
}

/// The default per-task overrides: straw's capture radius 1 px (its 2.3 mm clearance), LEGO's
/// yaw grasp tolerance 15 degrees.
fn default_task_difficulties() -> TaskDifficulties {
    TaskDifficulties {
        straw: TaskDifficulty {
            pixels: Some(1.0),
            ..TaskDifficulty::default()
        },
        lego: TaskDifficulty {
            grasp_yaw_deg: Some(15.0),
            ..TaskDifficulty::default()
        },
        ..TaskDifficulties::default()
    }
}

impl Default for Difficulty {
    fn default() -> Self {
        Difficulty::WristPixels {
            pixels: 2.5,
            keyed_pixels: default_keyed_pixels(),
            tasks: default_task_difficulties(),
        }
    }
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            image_side: 64,
            supersample: 2,
            control_hz: 10.0,
            max_steps: 120,
            expert_noise: 0.002,
            difficulty: Difficulty::default(),
            jam_touches: 3,
            missed_grasp_demos: 0.3,
            off_centre_touch_demos: 0.2,
            conditions: ConditionStrengths::default(),
            scene: SceneConfig::default(),
        }
    }
}

/// Densities and strengths of the visual conditions; chosen at evaluation time, never applied to
/// demonstrations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ConditionStrengths {
    /// Number of distractor objects placed near the target under `clutter`.
    pub clutter_objects: usize,
    /// Relative change of light intensity under `lighting` (0 = none, 1 = strong).
    pub lighting_strength: f32,
    /// Number of moving specular spots under `glare`.
    pub glare_spots: usize,
    /// Peak brightness added by a glare spot, in [0, 1].
    pub glare_strength: f32,
}

impl Default for ConditionStrengths {
    fn default() -> Self {
        ConditionStrengths {
            clutter_objects: 4,
            lighting_strength: 0.6,
            glare_spots: 2,
            glare_strength: 0.8,
        }
    }
}

impl SimConfig {
    /// Rejects impossible values, naming the field.
    ///
    /// # Errors
    /// [`CoreError::Config`] naming the first bad field.
    pub fn validate(&self) -> Result<()> {
        if self.image_side == 0 || !self.image_side.is_multiple_of(16) {
            return Err(CoreError::config(
                "sim.image_side",
                format!(
                    "{} is not a positive multiple of 16 (the patch grid is 16x16)",
                    self.image_side
                ),
            ));
        }
        if !(1..=8).contains(&self.supersample) {
            return Err(CoreError::config("sim.supersample", "must be in 1..=8"));
        }
        if self.control_hz.is_nan() || self.control_hz <= 0.0 {
            return Err(CoreError::config("sim.control_hz", "must be > 0"));
        }
        if self.max_steps == 0 {
            return Err(CoreError::config("sim.max_steps", "must be > 0"));
        }
        if self.expert_noise.is_nan() || self.expert_noise < 0.0 {
            return Err(CoreError::config("sim.expert_noise", "must be >= 0"));
        }
        if let Difficulty::WristPixels {
            pixels,
            keyed_pixels,
            tasks,
        } = self.difficulty
        {
            let mut fields = vec![
                ("sim.difficulty.pixels".to_string(), Some(pixels)),
                (
                    "sim.difficulty.keyed_pixels".to_string(),
                    Some(keyed_pixels),
                ),
            ];
            for task in TaskName::ALL {
                let t = tasks.get(task);
                let prefix = format!("sim.difficulty.tasks.{task}");
                fields.push((format!("{prefix}.pixels"), t.pixels));
                fields.push((format!("{prefix}.grasp_mm"), t.grasp_mm));
                fields.push((format!("{prefix}.grasp_yaw_deg"), t.grasp_yaw_deg));
            }
            for task in [TaskName::Straw, TaskName::Hose] {
                if tasks.get(task).grasp_yaw_deg.is_some() {
                    return Err(CoreError::config(
                        format!("sim.difficulty.tasks.{task}.grasp_yaw_deg"),
                        format!(
                            "{task} is round (it grasps at any yaw); \
                             only lego and connector take a yaw grasp tolerance"
                        ),
                    ));
                }
            }
            for (field, v) in fields {
                if let Some(v) = v
                    && !(v.is_finite() && v > 0.0)
                {
                    return Err(CoreError::config(
                        field,
                        format!("{v} must be a finite number > 0"),
                    ));
                }
            }
        }
        if self.jam_touches == 0 {
            return Err(CoreError::config("sim.jam_touches", "must be >= 1"));
        }
        if self.scene.distractors > MAX_SCENE_DISTRACTORS {
            return Err(CoreError::config(
                "sim.scene.distractors",
                format!(
                    "{} is more than the table holds around a target (at most {MAX_SCENE_DISTRACTORS})",
                    self.scene.distractors
                ),
            ));
        }
        for (field, v) in [
            ("sim.missed_grasp_demos", self.missed_grasp_demos),
            ("sim.off_centre_touch_demos", self.off_centre_touch_demos),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(CoreError::config(field, format!("{v} is not in [0, 1]")));
            }
        }
        let c = &self.conditions;
        if !(0.0..=1.0).contains(&c.lighting_strength) {
            return Err(CoreError::config(
                "sim.conditions.lighting_strength",
                "must be in [0, 1]",
            ));
        }
        if !(0.0..=1.0).contains(&c.glare_strength) {
            return Err(CoreError::config(
                "sim.conditions.glare_strength",
                "must be in [0, 1]",
            ));
        }
        Ok(())
    }
}
