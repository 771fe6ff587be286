//! [`plan()`]: which experiments the reproduction holds, what each one trains and evaluates,
//! where its run directory and report lie, and the marker of a finished one.

use std::path::{Path, PathBuf};

use actgaze_core::config::{BoxLabels, GroundingKind, Method};
use actgaze_core::stage;
use actgaze_core::{Condition, ExperimentConfig, Stage, TaskName};
use serde::{Deserialize, Serialize};

use crate::report::Methods;

/// One experiment of the reproduction.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Experiment {
    /// The standard pipeline on a task.
    Main(TaskName),
    /// Without counterfactual supervision.
    NoCf(TaskName),
    /// Without staged training.
    Joint(TaskName),
    /// The robustness task's policies under a condition.
    Robust(Condition),
    /// Refinement round `k >= 2`.
    Round(usize),
    /// A visual-grounding baseline of Table III on a task.
    Grounding {
        /// The task.
        task: TaskName,
        /// The baseline.
        kind: GroundingKind,
        /// Its box labels.
        labels: BoxLabels,
    },
    /// The paper-literal Stage II loss (camera-mass weight 0) on the main run's Stage I policy.
    Literal(TaskName),
}

impl Experiment {
    /// The id: directory, marker and log name.
    pub fn id(&self) -> String {
        match self {
            Experiment::Main(t) => format!("main-{t}"),
            Experiment::NoCf(t) => format!("nocf-{t}"),
            Experiment::Joint(t) => format!("joint-{t}"),
            Experiment::Robust(c) => format!("robust-{c}"),
            Experiment::Round(k) => format!("round-{k}"),
            Experiment::Literal(t) => format!("literal-{t}"),
            Experiment::Grounding { task, .. } => {
                format!(
                    "{}-{task}",
                    self.stage().map(|s| s.output()).unwrap_or_default()
                )
            }
        }
    }

    /// The training stage of a grounding experiment.
    pub fn stage(&self) -> Option<Stage> {
        match self {
            Experiment::Grounding { kind, labels, .. } => Some(Stage::Grounding {
                kind: *kind,
                labels: *labels,
            }),
            _ => None,
        }
    }

    /// The task whose demonstrations and run the experiment uses.
    pub fn task(&self, cfg: &ExperimentConfig) -> TaskName {
        match self {
            Experiment::Main(t)
            | Experiment::NoCf(t)
            | Experiment::Joint(t)
            | Experiment::Literal(t) => *t,
            Experiment::Grounding { task, .. } => *task,
            Experiment::Robust(_) => cfg.reproduce.robustness_task,
            Experiment::Round(_) => cfg.reproduce.refinement_task,
        }
    }

    /// The run directory the experiment trains into or evaluates, under the output directory:
    /// its id, except that a robustness condition evaluates the task's main run and the
    /// refinement rounds share `rounds-<task>`.
    pub fn run_dir(&self, cfg: &ExperimentConfig, out: &Path) -> PathBuf {
        out.join(self.dir_name(cfg))
    }

    /// [`Experiment::run_dir`] relative to the output directory.
    fn dir_name(&self, cfg: &ExperimentConfig) -> String {
        match self {
            Experiment::Robust(_) => Experiment::Main(self.task(cfg)).id(),
            Experiment::Round(_) => format!("rounds-{}", self.task(cfg)),
            _ => self.id(),
        }
    }

    /// The experiment's `report.json`-style file, relative to the output directory.
    pub fn report_path(&self, cfg: &ExperimentConfig) -> String {
        format!("{}/{}.json", self.dir_name(cfg), self.report_stem())
    }

    /// The stem of the report the experiment writes in its [`Experiment::run_dir`].
    pub fn report_stem(&self) -> String {
        match self {
            Experiment::Robust(c) => format!("report-{c}"),
            Experiment::Round(k) => format!("report-r{k}"),
            _ => "report".into(),
        }
    }

    /// The experiments whose outputs this one reads.
    pub fn deps(&self, cfg: &ExperimentConfig) -> Vec<String> {
        match self {
            Experiment::Main(_) => vec![],
            // The joint ablation's budget is the main run's Stage I steps (and its start the
            // main run's pretraining).
            Experiment::NoCf(t)
            | Experiment::Joint(t)
            | Experiment::Literal(t)
            | Experiment::Grounding { task: t, .. } => {
                vec![Experiment::Main(*t).id()]
            }
            Experiment::Robust(_) => vec![Experiment::Main(cfg.reproduce.robustness_task).id()],
            Experiment::Round(2) => vec![Experiment::Main(cfg.reproduce.refinement_task).id()],
            Experiment::Round(k) => vec![Experiment::Round(k - 1).id()],
        }
    }
}

impl Experiment {
    /// The config the experiment trains with: `cfg` on the experiment's task, and for
    /// `literal-<task>` the paper's Stage II loss ([`literal_config`]).
    pub fn config(&self, cfg: &ExperimentConfig) -> ExperimentConfig {
        let mut c = cfg.clone();
        c.task = self.task(cfg);
        match self {
            Experiment::Literal(_) => literal_config(&c),
            _ => c,
        }
    }

    /// The checkpoints the experiment takes from its task's `main-<task>` run before it trains,
    /// in order.
    pub fn inherits(&self) -> Vec<Inherit> {
        let same = |name: &str, required: bool| Inherit {
            from: name.into(),
            to: name.into(),
            required,
        };
        match self {
            Experiment::Main(_) | Experiment::Robust(_) => vec![],
            Experiment::NoCf(_) => vec![same(stage::STAGE1, true), same(stage::BASE, true)],
            // The joint run starts where the main run's Stage I started (its pretraining, when
            // there is one) and trains for the steps it took plus Stage III's.
            Experiment::Joint(_) => vec![same(stage::STAGE1, true), same(stage::PRETRAINED, false)],
            Experiment::Literal(_) | Experiment::Grounding { .. } => {
                vec![same(stage::STAGE1, true)]
            }
            // Round 2 refines the main run's Stage III policy.
            Experiment::Round(2) => vec![Inherit {
                from: stage::STAGE3.into(),
                to: Stage::Refine { round: 2 }.source(),
                required: true,
            }],
            Experiment::Round(_) => vec![],
        }
    }

    /// The stages the experiment trains in its run directory, in order (`main-<task>` trains the
    /// whole pipeline instead; a robustness condition trains nothing).
    pub fn stages(&self) -> Vec<Stage> {
        match self {
            Experiment::Main(_) | Experiment::Robust(_) => vec![],
            Experiment::NoCf(_) => vec![Stage::GazeActionOnly, Stage::Refine { round: 1 }],
            Experiment::Joint(_) => vec![Stage::Joint],
            Experiment::Literal(_) => vec![Stage::Gaze { round: 1 }],
            Experiment::Round(k) => vec![Stage::Gaze { round: *k }, Stage::Refine { round: *k }],
            Experiment::Grounding { .. } => self.stage().into_iter().collect(),
        }
    }

    /// The condition of the experiment's report.
    pub fn condition(&self) -> Condition {
        match self {
            Experiment::Robust(c) => *c,
            _ => Condition::Clean,
        }
    }

    /// The checkpoints the experiment's report evaluates in `run_dir` (none for `main-<task>`,
    /// whose pipeline writes its own report).
    pub fn methods(&self, run_dir: &Path) -> Option<Methods> {
        let only = |gaze: Option<(&str, &str)>, refined: Option<String>, method| Methods {
            base: None,
            gaze: gaze.map(|(g, p)| (g.to_string(), p.to_string())),
            refined,
            skip_base_episodes: true,
            method,
            execute_steps: None,
        };
        match self {
            Experiment::Main(_) => None,
            Experiment::Robust(_) => Some(Methods::standard(run_dir)),
            Experiment::NoCf(_) => Some(Methods {
                skip_base_episodes: true,
                ..Methods::standard(run_dir)
            }),
            Experiment::Joint(_) => Some(only(
                Some((stage::JOINT_GAZE, stage::JOINT)),
                Some(stage::JOINT.into()),
                Method::Actgaze,
            )),
            // S_GT of the head alone: no closed-loop episodes.
            Experiment::Literal(_) => Some(only(
                Some((stage::GAZE, stage::STAGE1)),
                None,
                Method::Actgaze,
            )),
            Experiment::Round(k) => {
                let (gaze, refine) = (Stage::Gaze { round: *k }, Stage::Refine { round: *k });
                Some(Methods {
                    gaze: Some((gaze.output(), gaze.source())),
                    ..only(None, Some(refine.output()), Method::Actgaze)
                })
            }
            Experiment::Grounding { kind, .. } => Some(only(
                None,
                self.stage().map(|s| s.output()),
                Method::of(*kind),
            )),
        }
    }
}

/// A checkpoint an experiment takes from its task's main run ([`Experiment::inherits`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Inherit {
    /// The checkpoint's name in the main run.
    pub from: String,
    /// Its name in the experiment's run.
    pub to: String,
    /// Whether the main run must have it (otherwise it is taken only when present).
    pub required: bool,
}

/// Every experiment of `cfg`, in scheduling priority: the long chains first (the refinement
/// task's main run and its rounds, the joint ablations), then the rest.
pub fn plan(cfg: &ExperimentConfig) -> Vec<Experiment> {
    let r = &cfg.reproduce;
    let mut mains = vec![r.refinement_task];
    for t in r
        .ablation_tasks
        .iter()
        .chain(&cfg.tasks)
        .chain(&r.grounding_tasks)
    {
        mains.push(*t);
    }
    mains.push(r.robustness_task);
    let mut seen = Vec::new();
    mains.retain(|t| {
        let new = !seen.contains(t);
        seen.push(*t);
        new
    });
    let mut out = vec![Experiment::Main(mains[0])];
    out.extend((2..=r.rounds).map(Experiment::Round));
    for t in &r.ablation_tasks {
        out.push(Experiment::Joint(*t));
    }
    for t in &mains[1..] {
        out.push(Experiment::Main(*t));
    }
    for t in &r.ablation_tasks {
        out.push(Experiment::NoCf(*t));
    }
    for c in &cfg.eval.conditions {
        if *c != Condition::Clean {
            out.push(Experiment::Robust(*c));
        }
    }
    if cfg.gaze.camera_mass_weight != 0.0 {
        out.extend(cfg.tasks.iter().map(|t| Experiment::Literal(*t)));
    }
    for t in &r.grounding_tasks {
        for kind in [GroundingKind::Cot, GroundingKind::Implicit] {
            for labels in [BoxLabels::Detector, BoxLabels::Oracle] {
                out.push(Experiment::Grounding {
                    task: *t,
                    kind,
                    labels,
                });
            }
        }
    }
    out
}

/// The config of [`Experiment::Literal`]'s run: `cfg` with the paper's Stage II loss, no
/// camera-mass term (`gaze.camera_mass_weight = 0`); everything else, the Stage II seeds and
/// steps included, is `cfg`'s, so the head differs from the main run's only by the loss.
pub fn literal_config(cfg: &ExperimentConfig) -> ExperimentConfig {
    let mut c = cfg.clone();
    c.gaze.camera_mass_weight = 0.0;
    c
}

/// The marker of a finished experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Done {
    /// The experiment's id.
    pub id: String,
    /// Its wall time, seconds.
    pub wall_s: f64,
    /// The backend it ran on.
    pub backend: String,
}

/// `done/<id>.json` under the output directory.
pub fn marker(out: &Path, id: &str) -> PathBuf {
    out.join("done").join(format!("{id}.json"))
}

/// Whether experiment `id` has finished.
pub fn is_done(out: &Path, id: &str) -> bool {
    marker(out, id).is_file()
}
