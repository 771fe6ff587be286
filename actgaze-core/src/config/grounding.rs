//! `method` and `[grounding]`: the visual-grounding baselines of the paper's Table III (CoT
//! grounding and implicit grounding), which `cargo xtask train` runs in place of Stage II and
//! Stage III when `method` names one, and `cargo xtask reproduce` runs on
//! `reproduce.grounding_tasks`.

use serde::{Deserialize, Serialize};

use crate::detector::DetectorNoise;
use crate::error::{CoreError, Result};

/// The training method after Stage I.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The paper's method: Stage II (gaze head) and Stage III (alignment).
    #[default]
    Actgaze,
    /// CoT grounding: boxes predicted first, the action expert conditioned on them.
    CotGrounding,
    /// Implicit grounding: a training-only decoder reconstructs the named objects' crops.
    ImplicitGrounding,
}

impl Method {
    /// The grounding baseline, `None` for ActGaze.
    pub fn grounding(self) -> Option<GroundingKind> {
        match self {
            Method::Actgaze => None,
            Method::CotGrounding => Some(GroundingKind::Cot),
            Method::ImplicitGrounding => Some(GroundingKind::Implicit),
        }
    }

    /// The method of a grounding baseline.
    pub fn of(kind: GroundingKind) -> Method {
        match kind {
            GroundingKind::Cot => Method::CotGrounding,
            GroundingKind::Implicit => Method::ImplicitGrounding,
        }
    }

    /// As in configs.
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Actgaze => "actgaze",
            Method::CotGrounding => "cot_grounding",
            Method::ImplicitGrounding => "implicit_grounding",
        }
    }
}

impl std::str::FromStr for Method {
    type Err = CoreError;
    fn from_str(s: &str) -> Result<Self> {
        [
            Method::Actgaze,
            Method::CotGrounding,
            Method::ImplicitGrounding,
        ]
        .into_iter()
        .find(|m| m.as_str() == s)
        .ok_or_else(|| {
            CoreError::config(
                "method",
                format!("unknown method `{s}` (actgaze, cot_grounding, implicit_grounding)"),
            )
        })
    }
}

/// Which visual-grounding baseline.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GroundingKind {
    /// CoT grounding (ECoT / GraspVLA style box prediction).
    Cot,
    /// Implicit grounding (ReconVLA style crop reconstruction).
    Implicit,
}

impl GroundingKind {
    /// `cot` or `implicit`: the stage and checkpoint name.
    pub fn as_str(self) -> &'static str {
        match self {
            GroundingKind::Cot => "cot",
            GroundingKind::Implicit => "implicit",
        }
    }

    /// The name in tables.
    pub fn title(self) -> &'static str {
        match self {
            GroundingKind::Cot => "CoT grounding",
            GroundingKind::Implicit => "Implicit grounding",
        }
    }
}

/// Where the baselines' boxes come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BoxLabels {
    /// The simulator's exact object boxes through the detector-noise model
    /// (`grounding.detector`), as Grounding-DINO would give them.
    #[default]
    Detector,
    /// The exact object boxes.
    Oracle,
}

impl BoxLabels {
    /// `detector` or `oracle`.
    pub fn as_str(self) -> &'static str {
        match self {
            BoxLabels::Detector => "detector",
            BoxLabels::Oracle => "oracle",
        }
    }
}

/// `[grounding]`: the baselines' losses, heads and box labels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GroundingConfig {
    /// Box labels of `cargo xtask train` (`reproduce` runs both).
    pub labels: BoxLabels,
    /// Weight of CoT grounding's box loss beside `L_act`.
    pub box_weight: f32,
    /// Weight of implicit grounding's reconstruction loss beside `L_act`.
    pub recon_weight: f32,
    /// Side of the reconstructed crops, pixels.
    pub crop_side: usize,
    /// Width of the grounding readout and heads.
    pub hidden: usize,
    /// How the detector errs on the exact boxes (`[grounding.detector]`, `labels = "detector"`).
    pub detector: DetectorNoise,
}

impl Default for GroundingConfig {
    fn default() -> Self {
        GroundingConfig {
            labels: BoxLabels::Detector,
            box_weight: 1.0,
            recon_weight: 1.0,
            crop_side: 16,
            hidden: 64,
            detector: DetectorNoise::default(),
        }
    }
}

impl GroundingConfig {
    /// Rejects weights that are negative or not finite and zero sizes, naming the field.
    ///
    /// # Errors
    /// [`CoreError::Config`].
    pub fn validate(&self) -> Result<()> {
        for (field, w) in [
            ("grounding.box_weight", self.box_weight),
            ("grounding.recon_weight", self.recon_weight),
        ] {
            if !(w >= 0.0 && w.is_finite()) {
                return Err(CoreError::config(field, "must be a finite number >= 0"));
            }
        }
        if self.crop_side == 0 {
            return Err(CoreError::config("grounding.crop_side", "must be > 0"));
        }
        if self.hidden == 0 {
            return Err(CoreError::config("grounding.hidden", "must be > 0"));
        }
        self.detector.validate()
    }
}
