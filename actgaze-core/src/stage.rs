//! The training stages of a run, named once: each stage's name in `metrics.jsonl` and of its
//! resume slots, the checkpoint it saves, the checkpoints it reads, and the salts of its seeds.
//!
//! Training writes these names and evaluation reads them, so they live here, beside the run
//! directory's layout ([`crate::run::RunLayout`]).
//!
//! ```
//! use actgaze_core::Stage;
//!
//! assert_eq!(Stage::Stage1.name(), "stage1");
//! assert_eq!(Stage::Refine { round: 1 }.output(), "stage3");
//! assert_eq!(Stage::Refine { round: 3 }.source(), "stage3-r2");
//! assert_eq!(Stage::Gaze { round: 3 }.output(), "gaze-r3");
//! ```

use std::fmt;

use crate::config::{BoxLabels, GroundingKind};

/// The perception pretraining's checkpoint.
pub const PRETRAINED: &str = "pretrained";
/// The Stage I policy.
pub const STAGE1: &str = "stage1";
/// The base continuation of Stage I (the fair baseline).
pub const BASE: &str = "base";
/// The Stage II gaze head.
pub const GAZE: &str = "gaze";
/// The Stage III (ActGaze) policy.
pub const STAGE3: &str = "stage3";
/// The joint ablation's policy.
pub const JOINT: &str = "joint";
/// The joint ablation's gaze head.
pub const JOINT_GAZE: &str = "joint-gaze";

/// One training stage of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Stage {
    /// Perception pretraining of the ViT before Stage I (`pretrain`, saves [`PRETRAINED`]).
    Pretrain,
    /// Stage I, policy initialization with `L_act` (`stage1`).
    Stage1,
    /// The base continuation: Stage I's policy trained on with `L_act` for Stage III's steps
    /// (`base`).
    Base,
    /// Stage II, action-to-gaze distillation on counterfactual relevance. Round 1 is the
    /// paper's (`stage2`, from `stage1`, saves `gaze`); round `k >= 2` of the iterative
    /// refinement learns from round `k - 1`'s policy (`stage2-rk`, saves `gaze-rk`).
    Gaze {
        /// Refinement round, from 1.
        round: usize,
    },
    /// The "without counterfactual supervision" ablation of Stage II: the head trained through
    /// the frozen policy's action loss alone (`stage2-nocf`, from `stage1`, saves `gaze`).
    GazeActionOnly,
    /// Stage III, gaze-to-action refinement, round `k` (`stage3`, or `stage3-rk` for `k >= 2`),
    /// from the policy [`Stage::source`] with the head of `Gaze { round: k }`.
    Refine {
        /// Refinement round, from 1.
        round: usize,
    },
    /// The "without staged training" ablation: policy and head trained together (`joint`,
    /// saves [`JOINT`] and [`JOINT_GAZE`]).
    Joint,
    /// The head phase of a visual-grounding baseline, the counterpart of Stage II: the fresh
    /// grounding part trained on Stage I's frozen policy with Stage II's optimizer settings and
    /// steps (`cot-head`, `implicit-oracle-head`, ...).
    GroundingHead {
        /// The baseline.
        kind: GroundingKind,
        /// Its box labels.
        labels: BoxLabels,
    },
    /// A visual-grounding baseline of Table III, the counterpart of Stage III: policy and
    /// grounding part from its head phase, trained with Stage III's optimizer settings, steps
    /// and batches (`cot`, `cot-oracle`, `implicit`, `implicit-oracle`).
    Grounding {
        /// The baseline.
        kind: GroundingKind,
        /// Its box labels.
        labels: BoxLabels,
    },
}

impl Stage {
    /// The name in `metrics.jsonl` and of the resume slots (`<name>.resume-a.*`).
    pub fn name(&self) -> String {
        match self {
            Stage::Pretrain => "pretrain".into(),
            Stage::Stage1 => STAGE1.into(),
            Stage::Base => BASE.into(),
            Stage::Gaze { round: 1 } => "stage2".into(),
            Stage::Gaze { round } => format!("stage2-r{round}"),
            Stage::GazeActionOnly => "stage2-nocf".into(),
            Stage::Refine { round: 1 } => STAGE3.into(),
            Stage::Refine { round } => format!("stage3-r{round}"),
            Stage::Joint => JOINT.into(),
            Stage::Grounding { kind, labels } => match labels {
                BoxLabels::Detector => kind.as_str().into(),
                BoxLabels::Oracle => format!("{}-oracle", kind.as_str()),
            },
            Stage::GroundingHead { kind, labels } => format!(
                "{}-head",
                Stage::Grounding {
                    kind: *kind,
                    labels: *labels
                }
                .name()
            ),
        }
    }

    /// The checkpoint the stage saves (the joint ablation also saves [`JOINT_GAZE`]).
    pub fn output(&self) -> String {
        match self {
            Stage::Pretrain => PRETRAINED.into(),
            Stage::Gaze { round: 1 } | Stage::GazeActionOnly => GAZE.into(),
            Stage::Gaze { round } => format!("gaze-r{round}"),
            other => other.name(),
        }
    }

    /// The policy a gaze or refinement stage of this round reads: Stage I's in round 1, the
    /// previous round's refined policy after it. Other stages read `stage1` (base) or nothing;
    /// for them this is `stage1`.
    pub fn source(&self) -> String {
        match self {
            Stage::Gaze { round } | Stage::Refine { round } if *round >= 2 => {
                format!("stage3-r{}", round - 1)
            }
            Stage::Grounding { kind, labels } => Stage::GroundingHead {
                kind: *kind,
                labels: *labels,
            }
            .output(),
            _ => STAGE1.into(),
        }
    }

    /// The gaze head a refinement round aligns with (`gaze`, `gaze-rk`).
    pub fn head(&self) -> String {
        match self {
            Stage::Refine { round } => Stage::Gaze { round: *round }.output(),
            Stage::Joint => JOINT_GAZE.into(),
            _ => GAZE.into(),
        }
    }

    /// The salts added to the run's seed: `(init, rng)` for the stage's fresh weights and for its
    /// data and flow generator. The policy stages share Stage I's initialization salt where they
    /// start from scratch, so the pretrained network's other weights and the joint ablation's
    /// start are Stage I's. Pretraining's generator is seeded apart (`seed ^ 0x9E7_0000`).
    ///
    /// The base continuation draws the same batches and flow samples as Stage III (rng salt 3):
    /// the two differ only in Stage III's alignment term, not in which data they saw. With its
    /// own stream the base's success moved by as much as the alignment did (straw, the quick
    /// preset: Stage III without the alignment term, `lambda_align = 0`, on Stage III's stream
    /// succeeded 17/50 against the base's 12/50 on another stream; README).
    pub fn salts(&self) -> (u64, u64) {
        match self {
            Stage::Pretrain => (1, 0),
            Stage::Stage1 => (1, 1),
            Stage::Base => (2, 3),
            Stage::Refine { .. } => (3, 3),
            Stage::Gaze { .. } | Stage::GazeActionOnly => (20, 21),
            Stage::Joint => (1, 4),
            Stage::GroundingHead { .. } => (5, 21),
            // Stage III's batches and flow draws, like the base; the grounding part comes from
            // the head phase.
            Stage::Grounding { .. } => (5, 3),
        }
    }
}

impl fmt::Display for Stage {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_outputs_and_sources_follow_the_rounds() {
        let all = [
            Stage::Pretrain,
            Stage::Stage1,
            Stage::Base,
            Stage::Gaze { round: 1 },
            Stage::Gaze { round: 2 },
            Stage::GazeActionOnly,
            Stage::Refine { round: 1 },
            Stage::Refine { round: 2 },
            Stage::Joint,
        ];
        let names: Vec<String> = all.iter().map(Stage::name).collect();
        assert_eq!(
            names,
            [
                "pretrain",
                "stage1",
                "base",
                "stage2",
                "stage2-r2",
                "stage2-nocf",
                "stage3",
                "stage3-r2",
                "joint"
            ]
        );
        let outputs: Vec<String> = all.iter().map(Stage::output).collect();
        assert_eq!(
            outputs,
            [
                "pretrained",
                "stage1",
                "base",
                "gaze",
                "gaze-r2",
                "gaze",
                "stage3",
                "stage3-r2",
                "joint"
            ]
        );
        assert_eq!(Stage::Refine { round: 2 }.source(), "stage3-r1");
        assert_eq!(Stage::Refine { round: 2 }.head(), "gaze-r2");
        assert_eq!(Stage::Gaze { round: 1 }.source(), "stage1");
        assert_eq!(Stage::Refine { round: 1 }.head(), "gaze");
        // The base continuation sees Stage III's batches and flow draws.
        assert_eq!(Stage::Base.salts().1, Stage::Refine { round: 1 }.salts().1);
        let cot = Stage::Grounding {
            kind: GroundingKind::Cot,
            labels: BoxLabels::Oracle,
        };
        assert_eq!(cot.output(), "cot-oracle");
        assert_eq!(cot.source(), "cot-oracle-head");
        let head = Stage::GroundingHead {
            kind: GroundingKind::Cot,
            labels: BoxLabels::Oracle,
        };
        assert_eq!(head.output(), "cot-oracle-head");
        assert_eq!(head.source(), "stage1");
        assert_eq!(head.salts().1, Stage::Gaze { round: 1 }.salts().1);
        assert_eq!(cot.salts().1, Stage::Base.salts().1);
        assert_ne!(Stage::Stage1.salts().1, Stage::Base.salts().1);
    }
}
