//! `ExperimentConfig`: the one root configuration of a run, read from TOML.
//!
//! Every section has defaults (the `quick` preset's values), unknown keys are rejected by the
//! parser with the key and line named, and [`ExperimentConfig::validate`] rejects impossible
//! values with the dotted field path (`gaze.k`, `sim.image_side`, ...).

// `!(x >= 0.0)` is deliberate throughout validation: it also rejects NaN, which `x < 0.0` lets
// through.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

mod grounding;
mod sim;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use grounding::{BoxLabels, GroundingConfig, GroundingKind, Method};
pub use sim::{
    ConditionStrengths, Difficulty, MAX_SCENE_DISTRACTORS, SceneConfig, SimConfig,
    TaskDifficulties, TaskDifficulty,
};

use crate::candidates::CandidateSet;
use crate::error::{CoreError, Result};
use crate::image::MaskFill;
use crate::normalizer::NormKind;
use crate::relevance_norm::RelevanceNorm;

/// The four precision tasks of the benchmark (the paper's appendix).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskName {
    /// Straw insertion: an 11.8 mm straw into a 13.8 mm cup opening.
    Straw,
    /// Hose insertion: a compliant 4.6 mm hose into a 5.0 mm opening.
    Hose,
    /// LEGO assembly: an eight-hole brick onto its mating brick.
    Lego,
    /// Connector plug-in: a 24-pin connector into its socket, 0.4 mm clearance.
    Connector,
}

impl TaskName {
    /// All tasks, in the paper's table order.
    pub const ALL: [TaskName; 4] = [
        TaskName::Straw,
        TaskName::Hose,
        TaskName::Lego,
        TaskName::Connector,
    ];

    /// The lowercase name used in configs, paths and reports.
    pub fn as_str(self) -> &'static str {
        match self {
            TaskName::Straw => "straw",
            TaskName::Hose => "hose",
            TaskName::Lego => "lego",
            TaskName::Connector => "connector",
        }
    }
}

impl std::fmt::Display for TaskName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for TaskName {
    type Err = CoreError;
    fn from_str(s: &str) -> Result<Self> {
        TaskName::ALL
            .into_iter()
            .find(|t| t.as_str() == s)
            .ok_or_else(|| {
                CoreError::config(
                    "task",
                    format!("unknown task `{s}` (straw, hose, lego, connector)"),
                )
            })
    }
}

/// Evaluation-time visual conditions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Condition {
    /// The demonstration distribution.
    Clean,
    /// Distractor objects of task-like shapes and colours near the target.
    Clutter,
    /// A strong global change of light intensity, direction and colour.
    Lighting,
    /// Moving specular spots.
    Glare,
}

impl Condition {
    /// All conditions.
    pub const ALL: [Condition; 4] = [
        Condition::Clean,
        Condition::Clutter,
        Condition::Lighting,
        Condition::Glare,
    ];

    /// The lowercase name used in configs, paths and reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Condition::Clean => "clean",
            Condition::Clutter => "clutter",
            Condition::Lighting => "lighting",
            Condition::Glare => "glare",
        }
    }
}

impl std::fmt::Display for Condition {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Condition {
    type Err = CoreError;
    fn from_str(s: &str) -> Result<Self> {
        Condition::ALL
            .into_iter()
            .find(|c| c.as_str() == s)
            .ok_or_else(|| {
                CoreError::config(
                    "condition",
                    format!("unknown condition `{s}` (clean, clutter, lighting, glare)"),
                )
            })
    }
}

/// Which implementation the networks' attention, softmax, LayerNorm and GELU use
/// (`actgaze_vision::fused`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kernels {
    /// The fused kernels with their own backward on burn-flex; burn's ops on other backends.
    #[default]
    Fused,
    /// burn's own ops everywhere (the reference the fused kernels are tested against).
    Decomposed,
}

impl Kernels {
    /// `fused` or `decomposed`, as in configs.
    pub fn as_str(self) -> &'static str {
        match self {
            Kernels::Fused => "fused",
            Kernels::Decomposed => "decomposed",
        }
    }
}

impl std::fmt::Display for Kernels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for Kernels {
    type Err = CoreError;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "fused" => Ok(Kernels::Fused),
            "decomposed" => Ok(Kernels::Decomposed),
            other => Err(CoreError::config(
                "kernels",
                format!("unknown kernels `{other}` (fused, decomposed)"),
            )),
        }
    }
}

/// The root configuration of an experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExperimentConfig {
    /// Preset or experiment name, written into reports.
    pub name: String,
    /// Master seed: data generation, initialization, sampling and evaluation derive from it.
    pub seed: u64,
    /// The task `cargo xtask train` runs.
    pub task: TaskName,
    /// The tasks `cargo xtask reproduce` runs (Tables I and II).
    pub tasks: Vec<TaskName>,
    /// The CPU kernels of attention, softmax, LayerNorm and GELU: `"fused"` (one op with its own
    /// backward each, on burn-flex; other backends take burn's ops) or `"decomposed"` (burn's
    /// ops everywhere, the reference).
    pub kernels: Kernels,
    /// The training method after Stage I: `"actgaze"` (Stage II and III), or a Table III
    /// baseline, `"cot_grounding"` or `"implicit_grounding"` (`[grounding]`).
    pub method: Method,
    /// Simulator.
    pub sim: SimConfig,
    /// Demonstration datasets.
    pub data: DataConfig,
    /// ViT vision encoder.
    pub vision: VisionConfig,
    /// VLA policy: prefix and flow-matching action expert.
    pub policy: PolicyConfig,
    /// Counterfactual relevance and the gaze head (Stage II).
    pub gaze: GazeConfig,
    /// Perception pretraining before Stage I (off by default).
    pub pretrain: PretrainConfig,
    /// Stage I: policy initialization.
    pub stage1: Stage1Config,
    /// Stage II: action-to-gaze distillation.
    pub stage2: Stage2Config,
    /// Stage III: gaze-to-action refinement.
    pub stage3: Stage3Config,
    /// Evaluation.
    pub eval: EvalConfig,
    /// What `cargo xtask reproduce` runs beyond Tables I and II.
    pub reproduce: ReproduceConfig,
    /// The visual-grounding baselines (Table III).
    pub grounding: GroundingConfig,
}

impl Default for ExperimentConfig {
    fn default() -> Self {
        ExperimentConfig {
            name: "default".into(),
            seed: 0,
            task: TaskName::Straw,
            tasks: TaskName::ALL.to_vec(),
            kernels: Kernels::default(),
            method: Method::default(),
            sim: SimConfig::default(),
            data: DataConfig::default(),
            vision: VisionConfig::default(),
            policy: PolicyConfig::default(),
            gaze: GazeConfig::default(),
            pretrain: PretrainConfig::default(),
            stage1: Stage1Config::default(),
            stage2: Stage2Config::default(),
            stage3: Stage3Config::default(),
            eval: EvalConfig::default(),
            reproduce: ReproduceConfig::default(),
            grounding: GroundingConfig::default(),
        }
    }
}

/// `[data]`: demonstration datasets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DataConfig {
    /// Expert demonstrations per task.
    pub demos_per_task: usize,
    /// Fraction of episodes held out for validation (split by episode).
    pub val_fraction: f32,
    /// Where datasets are cached, relative to the working directory.
    pub dir: PathBuf,
    /// Episodes per shard file.
    pub episodes_per_shard: usize,
    /// State and action normalization.
    pub norm: NormKind,
    /// A LeRobot v3.0 dataset directory to train on instead of the simulator's demonstrations
    /// (`cargo xtask train --dataset DIR`); unset, the default, generates and caches them.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub source: Option<PathBuf>,
    /// `[data.lerobot]`: which features of a LeRobot dataset feed the model.
    pub lerobot: LeRobotKeys,
}

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig {
            demos_per_task: 40,
            val_fraction: 0.1,
            dir: PathBuf::from("data"),
            episodes_per_shard: 10,
            norm: NormKind::ZScore,
            source: None,
            lerobot: LeRobotKeys::default(),
        }
    }
}

/// `[data.lerobot]`: the features of a LeRobot dataset (`data.source`) that feed the model's
/// three views, its state and its action, and how its frames are resized to `sim.image_side`.
/// The default keys are the ones actgaze's own writer uses (`cargo xtask demos --format
/// lerobot`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LeRobotKeys {
    /// The video feature read as the `head` view, e.g. `observation.images.cam_high`.
    pub head: String,
    /// The video feature read as the `wrist_left` view.
    pub wrist_left: String,
    /// The video feature read as the `wrist_right` view.
    pub wrist_right: String,
    /// The state feature (5 float values: x, y, z, yaw, gripper).
    pub state: String,
    /// The action feature (5 float values).
    pub action: String,
    /// How a frame is brought to `sim.image_side x sim.image_side`: `pad` (the default) keeps
    /// its aspect ratio and pads with black, `stretch` scales each axis on its own. Square
    /// frames (every dataset `demos --format lerobot` writes) come out the same either way.
    pub resize: ResizeMode,
}

/// How the LeRobot reader brings a camera's frames to the model's square side
/// (`data.lerobot.resize`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResizeMode {
    /// openpi's `resize_with_pad`: the longer side scaled to the side, the shorter one by the
    /// same factor (rounded down), the frame centred (the odd pixel of padding at the bottom
    /// or right) on black. A 640x480 camera at 64 px is 64x48 with 8 black rows above and
    /// below.
    #[default]
    Pad,
    /// Each axis scaled to the side on its own, distorting a non-square frame (640x480 at 64 px:
    /// 10x across, 7.5x down).
    Stretch,
}

impl Default for LeRobotKeys {
    fn default() -> Self {
        LeRobotKeys {
            head: "observation.images.head".into(),
            wrist_left: "observation.images.wrist_left".into(),
            wrist_right: "observation.images.wrist_right".into(),
            state: "observation.state".into(),
            action: "action".into(),
            resize: ResizeMode::Pad,
        }
    }
}

impl LeRobotKeys {
    /// The camera keys in view order (`head`, `wrist_left`, `wrist_right`).
    pub fn cameras(&self) -> [String; 3] {
        [
            self.head.clone(),
            self.wrist_left.clone(),
            self.wrist_right.clone(),
        ]
    }

    fn validate(&self) -> Result<()> {
        for (name, key) in [
            ("head", &self.head),
            ("wrist_left", &self.wrist_left),
            ("wrist_right", &self.wrist_right),
            ("state", &self.state),
            ("action", &self.action),
        ] {
            if key.trim().is_empty() {
                return Err(CoreError::config(
                    format!("data.lerobot.{name}"),
                    "must name a feature",
                ));
            }
        }
        let cams = self.cameras();
        if cams[0] == cams[1] || cams[0] == cams[2] || cams[1] == cams[2] {
            return Err(CoreError::config(
                "data.lerobot.head",
                format!("the three views need three different camera keys, got {cams:?}"),
            ));
        }
        Ok(())
    }
}

/// How the ViT turns the pixels of a view into its 16x16 grid of tokens (`vision.stem`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VisionStem {
    /// One linear map of each flattened `p x p` patch (`p = side / 16`), the original ViT
    /// patch embedding.
    Linear,
    /// A small convolutional stem: 3x3 convolutions of stride 2, a last convolution of the
    /// remaining odd stride, GELU between them and a 1x1 projection to `d_model`. Early
    /// convolutions learn where objects are far faster than a linear patch embedding from
    /// scratch.
    Conv,
}

/// How the ViT's position embedding starts (`vision.pos_embed`); it is learned either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PositionInit {
    /// Small random rows (normal, std 0.02), the original ViT: position must be learned.
    Random,
    /// The 2-D sine-cosine table (MAE): half the width codes the row, half the column, at
    /// geometric frequencies, so that a token's place on the grid can be read linearly from
    /// the first step.
    Sincos,
}

/// `[vision]`: the ViT encoder, weights shared across views.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VisionConfig {
    /// Token width.
    pub d_model: usize,
    /// Transformer blocks.
    pub layers: usize,
    /// Attention heads; must divide `d_model`.
    pub heads: usize,
    /// MLP hidden width as a multiple of `d_model`.
    pub mlp_ratio: usize,
    /// Patch embedding: `"conv"` (default) or `"linear"` (the network before the conv stem; a
    /// config or checkpoint written before this field existed reads as `"conv"`).
    pub stem: VisionStem,
    /// How the position embedding starts: `"sincos"` or `"random"`. Only the initialization
    /// differs, so a checkpoint loads whatever this says.
    pub pos_embed: PositionInit,
}

impl Default for VisionConfig {
    fn default() -> Self {
        VisionConfig {
            d_model: 64,
            layers: 2,
            heads: 4,
            mlp_ratio: 2,
            stem: VisionStem::Conv,
            pos_embed: PositionInit::Random,
        }
    }
}

/// `[policy]`: prefix tokens and the flow-matching action expert.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyConfig {
    /// Action chunk length `H`.
    pub chunk: usize,
    /// Actions of a chunk executed before replanning (`n_action_steps`), at most `chunk`.
    pub execute_steps: usize,
    /// Width of the action expert.
    pub expert_d_model: usize,
    /// Action expert layers.
    pub expert_layers: usize,
    /// Action expert heads; must divide `expert_d_model`.
    pub expert_heads: usize,
    /// Transformer layers over the whole prefix (0 = none).
    pub prefix_layers: usize,
    /// Maximum instruction length in tokens.
    pub max_language_tokens: usize,
    /// `t ~ Beta(a, b) * (1 - t_min) + t_min`: parameter `a`.
    pub time_beta_a: f32,
    /// Parameter `b` of the flow-time Beta distribution.
    pub time_beta_b: f32,
    /// Smallest flow time.
    pub time_min: f32,
    /// Euler steps from t = 1 to t = 0 at inference.
    pub inference_steps: usize,
    /// Also add an MLP embedding of the normalized robot state to every action-chunk token at
    /// the expert's input (the prefix's state token stays). `false` builds the network without
    /// it (a config or checkpoint written before this field existed reads as `true`).
    pub state_to_actions: bool,
    /// What the network's action chunk means: `"delta"` (each step's pose change, as the
    /// simulator takes it) or `"absolute"` (each step's target pose in the world, openpi's
    /// absolute actions: the first [`ABSOLUTE_DIMS`] action dimensions are the target of the
    /// first [`ABSOLUTE_DIMS`] state dimensions, the rest as they are). Absolute targets are
    /// learned from the state and the label (`state_{t+k} + delta_{t+k}`), and the policy turns
    /// them back into deltas against the state at the step it executes them. `"relative"` is
    /// the same targets minus the state the chunk was planned from (openpi's delta actions).
    /// The default is
    /// `"delta"`, so configs and checkpoints written before this field keep their meaning; the
    /// presets ask for `"absolute"`. These are transforms of the simulator's layout (`[x, y, z,
    /// yaw, opening]` states, `[dx, dy, dz, dyaw, grip]` actions): on a dataset whose state or
    /// action is not 5 wide (a LeRobot dataset of another robot), none of them applies and
    /// the chunks are its actions as recorded, the episode's last action repeated past its end,
    /// whatever this field says.
    pub action_space: ActionSpace,
}

/// How many leading action dimensions are poses of the leading state dimensions (x, y, z, yaw),
/// converted by [`ActionSpace::Absolute`].
pub const ABSOLUTE_DIMS: usize = 4;

/// What a policy's action chunk means (`policy.action_space`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionSpace {
    /// Pose changes per step (the simulator's action).
    #[default]
    Delta,
    /// Target poses in the world frame, one per step.
    Absolute,
    /// The same target poses relative to the robot's pose when the chunk was planned (openpi's
    /// `DeltaActions` transform: `target_{t+k} - state_t`). Targets as robust to a drifting
    /// execution as absolute ones, normalized over their own, much smaller, spread: an error
    /// of a few millimetres near the object weighs in the loss as it does in delta actions,
    /// not as a sliver of the whole workspace.
    Relative,
}

impl ActionSpace {
    /// Whether the chunk holds targets (absolute or relative) that the policy turns into
    /// deltas against the state at the step it executes them.
    pub fn is_target(self) -> bool {
        !matches!(self, ActionSpace::Delta)
    }
}

impl Default for PolicyConfig {
    fn default() -> Self {
        PolicyConfig {
            chunk: 8,
            execute_steps: 4,
            expert_d_model: 64,
            expert_layers: 2,
            expert_heads: 4,
            prefix_layers: 0,
            max_language_tokens: 16,
            time_beta_a: 1.5,
            time_beta_b: 1.0,
            time_min: 0.001,
            inference_steps: 10,
            state_to_actions: true,
            action_space: ActionSpace::Delta,
        }
    }
}

/// `[gaze]`: counterfactual interventions and the gaze head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GazeConfig {
    /// Candidate block side in patches (paper: 2).
    pub block: usize,
    /// Candidate stride in patches: 2 gives 64 candidates per view, 1 gives 225.
    pub stride: usize,
    /// Candidates sampled per view per step (paper: K = 2).
    pub k: usize,
    /// Fill of a masked camera view.
    pub mask_fill: MaskFillConfig,
    /// Blur standard deviation in patch sides (1.0 = one patch side).
    pub blur_sigma_patches: f32,
    /// Normalization of relevance within a candidate set and over views.
    pub relevance_norm: RelevanceNorm,
    /// Draws of (t, noise) averaged per relevance estimate (M).
    pub draws: usize,
    /// Hidden width of the gaze MLP.
    pub hidden: usize,
    /// Hidden layers of the gaze MLP.
    pub hidden_layers: usize,
    /// Weight of the camera-mass cross-entropy between `w` and the per-view mass of `g_hat`
    /// (0 = the paper-literal loss).
    pub camera_mass_weight: f32,
    /// How a variant's response is measured (see [`RelevanceEstimator`]).
    pub estimator: RelevanceEstimator,
}

/// `[gaze] estimator`: how the response of a variant `S` is measured.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RelevanceEstimator {
    /// The paper's literal `r_t(S) = L_act(I(I_t; S)) - L_act(I_t)` under the same flow time,
    /// noise and target velocity `u`. It carries the cross term `2 dv . (v_clean - u)`, which
    /// dominates for a small change `dv` of the predicted velocity.
    #[default]
    LossDifference,
    /// `||v(I(I_t; S)) - v(I_t)||^2` (the mean over chunk and action dimensions): the predictive
    /// value of the appendix, `V(S) = E||Y_hat - Y_hat^{-S}||^2` (eqs. 8-9: the expected loss
    /// difference of a calibrated model), without the cross term's noise; never negative.
    PredictionChange,
}

impl RelevanceEstimator {
    /// The name written in configs and reports.
    pub fn as_str(self) -> &'static str {
        match self {
            RelevanceEstimator::LossDifference => "loss_difference",
            RelevanceEstimator::PredictionChange => "prediction_change",
        }
    }
}
impl Default for GazeConfig {
    fn default() -> Self {
        GazeConfig {
            block: 2,
            stride: 2,
            k: 2,
            mask_fill: MaskFillConfig::Zero,
            blur_sigma_patches: 1.0,
            relevance_norm: RelevanceNorm::default(),
            draws: 1,
            hidden: 128,
            hidden_layers: 2,
            camera_mass_weight: 1.0,
            estimator: RelevanceEstimator::LossDifference,
        }
    }
}

/// Fill of a masked camera view, as written in a config.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MaskFillConfig {
    /// Black.
    Zero,
    /// The dataset's mean colour.
    DatasetMean,
}

impl MaskFillConfig {
    /// The concrete fill, given the dataset's mean colour.
    pub fn resolve(self, dataset_mean: [f32; 3]) -> MaskFill {
        match self {
            MaskFillConfig::Zero => MaskFill::Zero,
            MaskFillConfig::DatasetMean => MaskFill::Mean(dataset_mean),
        }
    }
}

/// Optimizer and loop settings shared by every stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimConfig {
    /// Optimization steps (the cap, for Stage I).
    pub steps: usize,
    /// Frames per batch.
    pub batch_size: usize,
    /// Peak AdamW learning rate.
    pub lr: f64,
    /// AdamW weight decay.
    pub weight_decay: f32,
    /// Linear warm-up steps before cosine decay.
    pub warmup_steps: usize,
    /// Global gradient-norm clip (0 = off).
    pub grad_clip: f32,
    /// Steps between validation passes.
    pub val_every: usize,
    /// Steps between checkpoints.
    pub checkpoint_every: usize,
    /// Micro-batches per batch in the action-loss-only stages (Stage I and the base): the
    /// forward and backward of each run in turn and the gradients are summed, which gives the
    /// batch's gradient faster on burn-flex (smaller tensors stay in cache). 1 = off.
    pub shards: usize,
}

impl Default for OptimConfig {
    fn default() -> Self {
        OptimConfig::with_steps(1000, 1e-3)
    }
}

impl OptimConfig {
    fn with_steps(steps: usize, lr: f64) -> Self {
        OptimConfig {
            steps,
            batch_size: 16,
            lr,
            weight_decay: 1e-4,
            warmup_steps: steps / 20,
            grad_clip: 1.0,
            val_every: (steps / 10).max(1),
            checkpoint_every: (steps / 4).max(1),
            shards: 1,
        }
    }

    fn validate(&self, section: &str) -> Result<()> {
        let f = |name: &str| format!("{section}.{name}");
        if self.steps == 0 {
            return Err(CoreError::config(f("steps"), "must be > 0"));
        }
        if self.batch_size == 0 {
            return Err(CoreError::config(f("batch_size"), "must be > 0"));
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(CoreError::config(f("lr"), "must be a finite number > 0"));
        }
        if !(self.weight_decay >= 0.0) {
            return Err(CoreError::config(f("weight_decay"), "must be >= 0"));
        }
        if self.warmup_steps > self.steps {
            return Err(CoreError::config(
                f("warmup_steps"),
                "must not exceed steps",
            ));
        }
        if !(self.grad_clip >= 0.0) {
            return Err(CoreError::config(f("grad_clip"), "must be >= 0 (0 = off)"));
        }
        if self.val_every == 0 {
            return Err(CoreError::config(f("val_every"), "must be > 0"));
        }
        if self.checkpoint_every == 0 {
            return Err(CoreError::config(f("checkpoint_every"), "must be > 0"));
        }
        if self.shards == 0 || self.shards > self.batch_size {
            return Err(CoreError::config(
                f("shards"),
                format!(
                    "{} must lie in 1..=batch_size ({})",
                    self.shards, self.batch_size
                ),
            ));
        }
        Ok(())
    }
}

/// `[pretrain]`: perception pretraining of the ViT before Stage I, a stand-in for the pretrained
/// vision-language backbone the paper's VLA starts from (ours starts from scratch). The encoder
/// regresses where the object's grasp point and the target's entry are, in the world and
/// relative to the gripper, from the vision tokens through a small attention-pooling head that
/// is dropped afterwards; Stage I (and the joint ablation) then start from its weights. Every
/// method shares it, so comparisons stay paired. `steps = 0` (the default) is off.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PretrainConfig {
    /// Optimizer and loop (`[pretrain.optim]`); `steps = 0` skips the pretraining.
    pub optim: OptimConfig,
    /// What the pretraining locates (see [`PretrainTargets`]).
    pub targets: PretrainTargets,
    /// Weight of the keypoint term: each view's tokens also locate [`PretrainConfig::targets`]'
    /// points projected into that view (a cross-entropy over the view's 256 tokens against a
    /// Gaussian of one patch around each projection, where it falls inside the image), a dense
    /// per-token signal where a small object covers a few pixels. 0 (the default) is off.
    pub keypoint_weight: f32,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        PretrainConfig {
            optim: OptimConfig::with_steps(0, 1e-3),
            targets: PretrainTargets::Objects,
            keypoint_weight: 0.0,
        }
    }
}

/// `[pretrain] targets`: what the perception pretraining regresses and, with the keypoint term,
/// locates per token.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PretrainTargets {
    /// Generic grounding, as a VLM backbone is pretrained on: the pose of the two objects the
    /// instruction names (the manipulated object's and the target object's centres, in the
    /// world and relative to the gripper and to each other, and their yaws), and the keypoint
    /// term's map puts every object of the scene at its centre (task objects, holders and
    /// distractors alike). Never the grasp region, the tip or the opening that define S_GT's
    /// ground truth. The presets' choice.
    #[default]
    Objects,
    /// The privileged ablation: the grasp point, the target's entry and the object's tip, the
    /// centres of the very parts that define the ground truth (the pretraining of the runs
    /// before 2026-12-21). It tells the base policy where to look; off in every preset.
    TaskParts,
    /// No pretraining targets at all: Stage I starts from a randomly initialized encoder
    /// (as `steps = 0`).
    None,
}

impl PretrainTargets {
    /// The name written in configs and in `report.json`'s `pretrain_targets`.
    pub fn as_str(self) -> &'static str {
        match self {
            PretrainTargets::Objects => "objects",
            PretrainTargets::TaskParts => "task_parts",
            PretrainTargets::None => "none",
        }
    }
}

/// `[stage1]`: policy initialization.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Stage1Config {
    /// Optimizer and loop (`[stage1.optim]`); `steps` is the cap.
    pub optim: OptimConfig,
    /// Stop once the validation action loss falls below this (paper: 0.002).
    pub eps_act: f32,
    /// Keep the ViT's weights fixed (as trained by `[pretrain]`, or at their initialization)
    /// in Stage I, the base continuation and Stage III; only the prefix's language and state
    /// embeddings and the action expert learn (openpi's freeze filters do the same for a
    /// pretrained backbone). Off by default.
    pub freeze_vision: bool,
    /// With `freeze_vision`, the host memory (MiB) the frozen ViT's tokens may take when each
    /// frame's are cached after its first encoding, so that later steps skip the ViT; the
    /// cache is used only when every frame of the dataset fits, and 0 turns it off. 4096 by
    /// default (the quick preset's 120 demonstrations take 560-690 MiB).
    pub vision_cache_mib: usize,
}

impl Default for Stage1Config {
    fn default() -> Self {
        Stage1Config {
            optim: OptimConfig::with_steps(1500, 1e-3),
            eps_act: 0.002,
            freeze_vision: false,
            vision_cache_mib: 4096,
        }
    }
}

/// `[stage2]`: gaze-head distillation with the policy frozen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Stage2Config {
    /// Optimizer and loop (`[stage2.optim]`).
    pub optim: OptimConfig,
}

impl Default for Stage2Config {
    fn default() -> Self {
        Stage2Config {
            optim: OptimConfig::with_steps(400, 1e-3),
        }
    }
}

/// One value per benchmark task (`<table>.tasks.<task>` in a config), each left out of the
/// written config while it is the default.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PerTask<T: Default + PartialEq> {
    /// Straw's.
    #[serde(skip_serializing_if = "is_default")]
    pub straw: T,
    /// Hose's.
    #[serde(skip_serializing_if = "is_default")]
    pub hose: T,
    /// LEGO's.
    #[serde(skip_serializing_if = "is_default")]
    pub lego: T,
    /// The connector's.
    #[serde(skip_serializing_if = "is_default")]
    pub connector: T,
}

fn is_default<T: Default + PartialEq>(value: &T) -> bool {
    *value == T::default()
}

impl<T: Default + PartialEq + Clone> PerTask<T> {
    /// The value of `task`.
    pub fn get(&self, task: TaskName) -> T {
        match task {
            TaskName::Straw => self.straw.clone(),
            TaskName::Hose => self.hose.clone(),
            TaskName::Lego => self.lego.clone(),
            TaskName::Connector => self.connector.clone(),
        }
    }

    /// Whether every task has the default.
    pub fn is_empty(&self) -> bool {
        TaskName::ALL.iter().all(|&t| is_default(&self.get(t)))
    }
}

/// One task's own Stage III settings (`[stage3.tasks.<task>]`), each overriding `[stage3]`'s.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Stage3Task {
    /// `lambda_align` on this task.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lambda_align: Option<f32>,
}

/// `[stage3]`: gaze-to-action refinement.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Stage3Config {
    /// Optimizer and loop (`[stage3.optim]`); the base policy is Stage I continued for as many
    /// steps.
    pub optim: OptimConfig,
    /// `lambda_align`, the weight of `||alpha - g_hat||^2`.
    pub lambda_align: f32,
    /// How `||alpha - g_hat||^2` is scaled (see [`AlignmentScale`]).
    pub alignment: AlignmentScale,
    /// Resolve conflicts between the action and alignment gradients with PCGrad.
    pub pcgrad: bool,
    /// Per-task overrides (`[stage3.tasks.<task>]`), left out of a written config when empty.
    #[serde(skip_serializing_if = "PerTask::is_empty")]
    pub tasks: PerTask<Stage3Task>,
}

impl Stage3Config {
    /// `lambda_align` on `task`: its `[stage3.tasks.<task>]` value, or `[stage3]`'s.
    pub fn lambda_align(&self, task: TaskName) -> f32 {
        self.tasks
            .get(task)
            .lambda_align
            .unwrap_or(self.lambda_align)
    }

    /// The weight on the paper's summed `||alpha - g_hat||^2` on `task` for maps of `patches`
    /// patches: [`Stage3Config::lambda_align`], times `patches` with
    /// [`AlignmentScale::PerPatch`].
    pub fn align_weight(&self, task: TaskName, patches: usize) -> f32 {
        let lambda = self.lambda_align(task);
        match self.alignment {
            AlignmentScale::Sum => lambda,
            AlignmentScale::PerPatch => lambda * patches as f32,
        }
    }
}

impl Default for Stage3Config {
    fn default() -> Self {
        Stage3Config {
            optim: OptimConfig::with_steps(500, 3e-4),
            lambda_align: 1.0,
            alignment: AlignmentScale::Sum,
            pcgrad: true,
            tasks: PerTask::default(),
        }
    }
}

/// `[stage3] alignment`: the scale of the alignment term.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlignmentScale {
    /// The paper's `||alpha - g_hat||^2`, summed over the `V * 256` patches of two maps that
    /// each sum to 1: about 0.003 for maps 2-3x apart, so its weight depends on the patch count.
    #[default]
    Sum,
    /// The same squared error on maps scaled to a mean of 1 per patch (each map times `P =
    /// V * 256`), averaged over the patches: `P * ||alpha - g_hat||^2`. The paper's term times
    /// the constant `P`, so that `lambda_align` means the same at any image size.
    PerPatch,
}

/// `[reproduce]`: the experiments of `cargo xtask reproduce` beyond Tables I and II (which
/// cover `tasks`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReproduceConfig {
    /// Tasks of the ablation table (without counterfactual supervision, without staged training).
    pub ablation_tasks: Vec<TaskName>,
    /// Task of the robustness table.
    pub robustness_task: TaskName,
    /// Task of the iterative-refinement table.
    pub refinement_task: TaskName,
    /// Refinement rounds after round 0 (the base policy); round 1 is the standard ActGaze run.
    pub rounds: usize,
    /// Experiments run at once, each in its own process with one compute thread.
    pub jobs: usize,
    /// Tasks of Table III (the visual-grounding baselines against ActGaze; the paper's are hose
    /// and connector).
    pub grounding_tasks: Vec<TaskName>,
}

impl Default for ReproduceConfig {
    fn default() -> Self {
        ReproduceConfig {
            ablation_tasks: vec![TaskName::Straw, TaskName::Lego],
            robustness_task: TaskName::Lego,
            refinement_task: TaskName::Lego,
            rounds: 4,
            jobs: 2,
            grounding_tasks: vec![TaskName::Hose, TaskName::Connector],
        }
    }
}

/// `[eval]`: S_GT frames and closed-loop evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalConfig {
    /// Closed-loop episodes per task, condition and method.
    pub episodes: usize,
    /// First evaluation seed; evaluation seeds are disjoint from demonstration seeds.
    pub seed_start: u64,
    /// Conditions of `reproduce`'s robustness table (on `reproduce.robustness_task`; every
    /// policy is trained on clean demonstrations).
    pub conditions: Vec<Condition>,
    /// Held-out expert episodes from which S_GT frames are sampled.
    pub sgt_episodes: usize,
    /// Frames sampled per held-out episode, spread across its phases.
    pub sgt_frames_per_episode: usize,
    /// Episodes stepped in parallel by the vectorized environment.
    pub parallel_envs: usize,
    /// S_GT frames (spread evenly over the report's) on which the teacher's ceiling is measured
    /// after Stage II (`teacher.json`; 0 = not measured).
    pub teacher_frames: usize,
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            episodes: 50,
            seed_start: 1_000_000,
            conditions: vec![Condition::Clean, Condition::Clutter, Condition::Lighting],
            sgt_episodes: 10,
            sgt_frames_per_episode: 30,
            parallel_envs: 50,
            teacher_frames: 0,
        }
    }
}

impl ExperimentConfig {
    /// Parses a TOML document; `path` only names the source in errors.
    ///
    /// # Errors
    /// [`CoreError::ConfigParse`] for syntax errors, unknown keys and wrong types, naming the key.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self> {
        toml::from_str(text).map_err(|e| CoreError::ConfigParse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
    }

    /// Reads, parses and validates a TOML config file.
    ///
    /// # Errors
    /// [`CoreError::Io`] when the file cannot be read, [`CoreError::ConfigParse`] when it does
    /// not parse, [`CoreError::Config`] (with the file named) when a value is impossible.
    pub fn load(path: &Path) -> Result<Self> {
        let text = crate::io::read_to_string(path)?;
        let cfg = Self::from_toml_str(&text, path)?;
        cfg.validate().map_err(|e| match e {
            CoreError::Config { field, reason, .. } => CoreError::Config {
                field,
                reason,
                source_path: Some(path.to_path_buf()),
            },
            other => other,
        })?;
        Ok(cfg)
    }

    /// The config as TOML (the run directory's resolved `config.toml`).
    pub fn to_toml_string(&self) -> String {
        toml::to_string_pretty(self).expect("every config field serializes to TOML")
    }

    /// Rejects impossible values and combinations, naming the first bad field.
    ///
    /// # Errors
    /// [`CoreError::Config`] with the dotted field path.
    pub fn validate(&self) -> Result<()> {
        self.sim.validate()?;
        self.grounding.validate()?;
        self.reproduce.validate()?;
        if self.tasks.is_empty() {
            return Err(CoreError::config("tasks", "must name at least one task"));
        }
        self.data.validate()?;
        self.vision.validate()?;
        self.policy.validate()?;
        self.gaze.validate()?;
        self.pretrain.validate()?;
        self.stage1.validate()?;
        self.stage2.optim.validate("stage2")?;
        self.stage3.validate()?;
        self.eval.validate()?;
        Ok(())
    }
}

impl ReproduceConfig {
    /// Rejects impossible values of `[reproduce]`, naming the first bad field.
    ///
    /// # Errors
    /// [`CoreError::Config`] with the dotted field path.
    pub fn validate(&self) -> Result<()> {
        let r = self;
        if r.rounds == 0 {
            return Err(CoreError::config(
                "reproduce.rounds",
                "must be >= 1 (round 1 is the standard ActGaze run)",
            ));
        }
        if r.jobs == 0 {
            return Err(CoreError::config("reproduce.jobs", "must be >= 1"));
        }
        Ok(())
    }
}

impl DataConfig {
    /// Rejects impossible values of `[data]`, naming the first bad field.
    ///
    /// # Errors
    /// [`CoreError::Config`] with the dotted field path.
    pub fn validate(&self) -> Result<()> {
        let d = self;
        d.lerobot.validate()?;
        if d.demos_per_task < 2 {
            return Err(CoreError::config(
                "data.demos_per_task",
                "must be at least 2 (one training and one validation episode)",
            ));
        }
        if !(d.val_fraction > 0.0 && d.val_fraction < 1.0) {
            return Err(CoreError::config(
                "data.val_fraction",
                "must lie strictly between 0 and 1",
            ));
        }
        if d.episodes_per_shard == 0 {
            return Err(CoreError::config("data.episodes_per_shard", "must be > 0"));
        }
        Ok(())
    }
}

impl VisionConfig {
    /// Rejects impossible values of `[vision]`, naming the first bad field.
    ///
    /// # Errors
    /// [`CoreError::Config`] with the dotted field path.
    pub fn validate(&self) -> Result<()> {
        let v = self;
        for (field, value) in [
            ("vision.d_model", v.d_model),
            ("vision.layers", v.layers),
            ("vision.heads", v.heads),
        ] {
            if value == 0 {
                return Err(CoreError::config(field, "must be > 0"));
            }
        }
        if !v.d_model.is_multiple_of(v.heads) {
            return Err(CoreError::config(
                "vision.heads",
                format!("{} does not divide vision.d_model = {}", v.heads, v.d_model),
            ));
        }
        if v.mlp_ratio == 0 {
            return Err(CoreError::config("vision.mlp_ratio", "must be > 0"));
        }
        Ok(())
    }
}

impl PolicyConfig {
    /// Rejects impossible values of `[policy]`, naming the first bad field.
    ///
    /// # Errors
    /// [`CoreError::Config`] with the dotted field path.
    pub fn validate(&self) -> Result<()> {
        let p = self;
        for (field, value) in [
            ("policy.chunk", p.chunk),
            ("policy.expert_d_model", p.expert_d_model),
            ("policy.expert_layers", p.expert_layers),
            ("policy.expert_heads", p.expert_heads),
            ("policy.max_language_tokens", p.max_language_tokens),
            ("policy.inference_steps", p.inference_steps),
            ("policy.execute_steps", p.execute_steps),
        ] {
            if value == 0 {
                return Err(CoreError::config(field, "must be > 0"));
            }
        }
        if p.execute_steps > p.chunk {
            return Err(CoreError::config(
                "policy.execute_steps",
                format!("{} exceeds policy.chunk = {}", p.execute_steps, p.chunk),
            ));
        }
        if !p.expert_d_model.is_multiple_of(p.expert_heads) {
            return Err(CoreError::config(
                "policy.expert_heads",
                format!(
                    "{} does not divide policy.expert_d_model = {}",
                    p.expert_heads, p.expert_d_model
                ),
            ));
        }
        if !(p.time_beta_a > 0.0) || !(p.time_beta_b > 0.0) {
            return Err(CoreError::config(
                "policy.time_beta_a",
                "Beta parameters must be > 0",
            ));
        }
        if !(0.0..1.0).contains(&p.time_min) {
            return Err(CoreError::config("policy.time_min", "must lie in [0, 1)"));
        }
        Ok(())
    }
}

impl GazeConfig {
    /// Rejects impossible values of `[gaze]`, naming the first bad field.
    ///
    /// # Errors
    /// [`CoreError::Config`] with the dotted field path.
    pub fn validate(&self) -> Result<()> {
        let g = self;
        let set = CandidateSet::new(g.block, g.stride).map_err(|e| match e {
            CoreError::Config { field, reason, .. } => CoreError::config(field, reason),
            other => other,
        })?;
        if g.k == 0 || g.k > set.len() {
            return Err(CoreError::config(
                "gaze.k",
                format!(
                    "K = {} must lie in 1..={} (the {}x{} blocks at stride {} per view)",
                    g.k,
                    set.len(),
                    g.block,
                    g.block,
                    g.stride
                ),
            ));
        }
        if !(g.blur_sigma_patches >= 0.0) {
            return Err(CoreError::config("gaze.blur_sigma_patches", "must be >= 0"));
        }
        match g.relevance_norm {
            RelevanceNorm::Relu { tolerance } if !(tolerance >= 0.0) => {
                return Err(CoreError::config(
                    "gaze.relevance_norm.tolerance",
                    "must be >= 0",
                ));
            }
            RelevanceNorm::Softmax { temperature } if !(temperature > 0.0) => {
                return Err(CoreError::config(
                    "gaze.relevance_norm.temperature",
                    "must be > 0",
                ));
            }
            _ => {}
        }
        if g.draws == 0 {
            return Err(CoreError::config("gaze.draws", "must be > 0"));
        }
        if g.hidden == 0 || g.hidden_layers == 0 {
            return Err(CoreError::config(
                "gaze.hidden",
                "width and layers must be > 0",
            ));
        }
        if !(g.camera_mass_weight >= 0.0) {
            return Err(CoreError::config("gaze.camera_mass_weight", "must be >= 0"));
        }
        Ok(())
    }
}

impl PretrainConfig {
    /// Rejects impossible values of `[pretrain]`, naming the first bad field.
    ///
    /// # Errors
    /// [`CoreError::Config`] with the dotted field path.
    pub fn validate(&self) -> Result<()> {
        if self.optim.steps > 0 {
            self.optim.validate("pretrain")?;
        }
        let kw = self.keypoint_weight;
        if !(kw >= 0.0 && kw.is_finite()) {
            return Err(CoreError::config(
                "pretrain.keypoint_weight",
                "must be a finite number >= 0",
            ));
        }
        Ok(())
    }
}

impl Stage1Config {
    /// Rejects impossible values of `[stage1]`, naming the first bad field.
    ///
    /// # Errors
    /// [`CoreError::Config`] with the dotted field path.
    pub fn validate(&self) -> Result<()> {
        self.optim.validate("stage1")?;
        if !(self.eps_act >= 0.0) {
            return Err(CoreError::config("stage1.eps_act", "must be >= 0"));
        }
        Ok(())
    }
}

impl Stage3Config {
    /// Rejects impossible values of `[stage3]`, naming the first bad field.
    ///
    /// # Errors
    /// [`CoreError::Config`] with the dotted field path.
    pub fn validate(&self) -> Result<()> {
        self.optim.validate("stage3")?;
        let weights = std::iter::once(("stage3.lambda_align".to_string(), Some(self.lambda_align)))
            .chain(TaskName::ALL.into_iter().map(|task| {
                (
                    format!("stage3.tasks.{task}.lambda_align"),
                    self.tasks.get(task).lambda_align,
                )
            }));
        for (field, lambda) in weights {
            if let Some(l) = lambda
                && !(l >= 0.0 && l.is_finite())
            {
                return Err(CoreError::config(field, "must be a finite number >= 0"));
            }
        }
        Ok(())
    }
}

impl EvalConfig {
    /// Rejects impossible values of `[eval]`, naming the first bad field.
    ///
    /// # Errors
    /// [`CoreError::Config`] with the dotted field path.
    pub fn validate(&self) -> Result<()> {
        let e = self;
        if e.episodes == 0 {
            return Err(CoreError::config("eval.episodes", "must be > 0"));
        }
        if e.conditions.is_empty() {
            return Err(CoreError::config(
                "eval.conditions",
                "must name at least one condition",
            ));
        }
        if e.sgt_episodes == 0 || e.sgt_frames_per_episode == 0 {
            return Err(CoreError::config(
                "eval.sgt_episodes",
                "S_GT needs at least one frame",
            ));
        }
        if e.parallel_envs == 0 {
            return Err(CoreError::config("eval.parallel_envs", "must be > 0"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests;
