//! The paper's experiments on the simulator and their combined tables: which experiments the
//! reproduction holds ([`plan`]), where each one's run directory and report lie, the marker of a
//! finished one, and the tables shaped like the paper's (`reproduce.json` and `reproduce.md`,
//! [`combine`], [`to_markdown`]) built from the finished experiments' reports. `cargo xtask
//! reproduce` trains and evaluates the experiments (as child processes) and writes these
//! tables.
//!
//! The experiments (ids in brackets; each writes its own run directory under the output
//! directory and, when finished, a marker `done/<id>.json`):
//!
//! | table | experiment |
//! |---|---|
//! | I, II | `main-<task>`: the standard pipeline (Stage I, II, base, III, clean report) per task |
//! | I | `literal-<task>`: the paper-literal Stage II loss (`gaze.camera_mass_weight = 0`, no camera-mass term) on `main-<task>`'s Stage I policy, scored by S_GT on the same held-out frames; planned only when the config's weight is not 0 already |
//! | ablation | `nocf-<task>`: Stage II without counterfactual supervision (the head learns only through the frozen policy's action loss on tokens rescaled by its map, `actgaze_core::Stage::GazeActionOnly`), then Stage III with that head; Stage I and base are `main-<task>`'s |
//! | ablation | `joint-<task>`: no staged training (`actgaze_core::Stage::Joint`), for the steps `main-<task>`'s Stage I took plus Stage III's (its `stage1` checkpoint is copied in) |
//! | robustness | `robust-<condition>`: `main-<task>`'s base and ActGaze under a condition |
//! | refinement | `round-<k>`, k >= 2: Stage II and III again from round k-1's policy (`rounds-<task>/`); round 0 is the base, round 1 the standard ActGaze run |
//! | III | `cot-<task>`, `cot-oracle-<task>`, `implicit-<task>`, `implicit-oracle-<task>` on `reproduce.grounding_tasks`: a visual-grounding baseline (`actgaze_core::Stage::Grounding`) from `main-<task>`'s Stage I policy for Stage III's steps, with detector or exact object boxes |
//!
//! The robustness reports score S_GT on the held-out frames rendered under their condition
//! (the same expert episodes and ground-truth boxes as the clean frames; only the images
//! differ), so the S_GT of a condition's column is measured under that condition.
//!
//! The "without counterfactual supervision" ablation is one interpretation of the paper, which
//! says only "train the gaze head only through the action objective": our head's map rescales
//! the frozen policy's vision tokens (`tokens * N * g`, the identity for a uniform map) so that
//! the action loss can reach the head at all. Other mechanisms (gating the tokens, cropping,
//! an attention bias) would fit that sentence too; the reproduction's Markdown says so beside
//! the table.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use actgaze_core::config::{BoxLabels, GroundingKind, Method};
use actgaze_core::run::{atomic_write, read_json, write_json};
use actgaze_core::stage;
use actgaze_core::{Condition, ExperimentConfig, Stage, TaskName};
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::markdown::Table;
use crate::report::{ACTGAZE, BASE, Methods, Records, Report, SgtTable, Success};
use crate::stats::{discordant, mcnemar_exact};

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

/// A row of Table I.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SgtRow {
    /// Task.
    pub task: String,
    /// S_GT of the three maps with the chance level (none before the task's run finished).
    pub s_gt: Option<SgtTable>,
    /// S_GT of a gaze head trained with the paper's Stage II loss (camera-mass weight 0) on the
    /// same Stage I policy, on the same frames (`literal-<task>`; the default head's when the
    /// config's weight is 0; absent in older `reproduce.json` files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gaze_head_paper_loss: Option<f64>,
}

/// A row of Table II.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuccessRow {
    /// Task.
    pub task: String,
    /// Base policy.
    pub base: Option<Success>,
    /// ActGaze.
    pub actgaze: Option<Success>,
    /// Exact McNemar p of ActGaze against base on the same episodes.
    pub p: Option<f64>,
}

/// A cell of the ablation or robustness table: success and, where computed, S_GT.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VariantCell {
    /// Method (`w/o CF supervision`, `w/o staged training`, `ActGaze`, `base`).
    pub method: String,
    /// Task or condition.
    pub column: String,
    /// Success.
    pub success: Success,
    /// S_GT of the variant's gaze head.
    pub s_gt_gaze: Option<f64>,
    /// S_GT of the variant's policy attention.
    pub s_gt_attention: Option<f64>,
}

/// A row of the iterative-refinement table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoundRow {
    /// Round (0 = base policy, 1 = ActGaze).
    pub round: usize,
    /// S_GT of the round's gaze head (none in round 0).
    pub s_gt_gaze: Option<f64>,
    /// S_GT of the round's policy attention.
    pub s_gt_attention: Option<f64>,
    /// Success of the round's policy.
    pub success: Option<Success>,
}

/// A row of Table III: one method on one task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GroundingRow {
    /// Task.
    pub task: String,
    /// `ActGaze`, `base`, or the baseline and its labels (`CoT grounding (detector boxes)`).
    pub method: String,
    /// Success on the paired evaluation seeds.
    pub success: Option<Success>,
    /// Exact McNemar p against ActGaze on the same seeds (none for ActGaze).
    pub p_vs_actgaze: Option<f64>,
    /// S_GT of the method's policy attention.
    pub s_gt_attention: Option<f64>,
}

/// Table III's method names, in the table's order.
pub fn grounding_method_name(kind: GroundingKind, labels: BoxLabels) -> String {
    format!("{} ({} boxes)", kind.title(), labels.as_str())
}

/// `reproduce.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Combined {
    /// Preset name.
    pub preset: String,
    /// Experiments finished.
    pub done: Vec<String>,
    /// Experiments not (yet) finished; their cells are missing.
    pub pending: Vec<String>,
    /// Table I (S_GT).
    pub table1: Vec<SgtRow>,
    /// Table II (success, base against ActGaze).
    pub table2: Vec<SuccessRow>,
    /// Ablation cells.
    pub ablation: Vec<VariantCell>,
    /// Robustness cells.
    pub robustness: Vec<VariantCell>,
    /// Iterative refinement.
    pub rounds: Vec<RoundRow>,
    /// Table III (visual-grounding baselines against ActGaze); empty in files written before
    /// it existed.
    #[serde(default)]
    pub table3: Vec<GroundingRow>,
    /// The report file behind each experiment's numbers (relative to the output directory).
    pub sources: BTreeMap<String, String>,
    /// Wall time of each finished experiment, seconds.
    pub wall_s: BTreeMap<String, f64>,
}

fn load_report(out: &Path, rel: &str) -> Option<Report> {
    read_json(&out.join(rel)).ok()
}

/// Builds the combined tables from the finished experiments' reports.
pub fn combine(cfg: &ExperimentConfig, out: &Path) -> Combined {
    let all = plan(cfg);
    let (done, pending): (Vec<String>, Vec<String>) = all
        .iter()
        .map(Experiment::id)
        .partition(|id| is_done(out, id));
    let mut sources = BTreeMap::new();
    let mut get = |exp: &Experiment| -> Option<Report> {
        let id = exp.id();
        if !is_done(out, &id) {
            return None;
        }
        let rel = exp.report_path(cfg);
        let r = load_report(out, &rel)?;
        sources.insert(id, rel);
        Some(r)
    };
    let r = &cfg.reproduce;
    let mut table1 = Vec::new();
    let mut table2 = Vec::new();
    let mut main_reports: BTreeMap<TaskName, Report> = BTreeMap::new();
    let mut main_tasks: Vec<TaskName> = cfg.tasks.clone();
    for t in r
        .ablation_tasks
        .iter()
        .chain([&r.robustness_task, &r.refinement_task])
        .chain(&r.grounding_tasks)
    {
        if !main_tasks.contains(t) {
            main_tasks.push(*t);
        }
    }
    for t in &main_tasks {
        if let Some(rep) = get(&Experiment::Main(*t)) {
            main_reports.insert(*t, rep);
        }
    }
    for t in &cfg.tasks {
        let rep = main_reports.get(t);
        let gaze_head_paper_loss = if cfg.gaze.camera_mass_weight == 0.0 {
            rep.and_then(|r| r.s_gt.gaze_head)
        } else {
            get(&Experiment::Literal(*t)).and_then(|r| r.s_gt.gaze_head)
        };
        table1.push(SgtRow {
            task: t.to_string(),
            s_gt: rep.map(|r| r.s_gt.clone()),
            gaze_head_paper_loss,
        });
        table2.push(SuccessRow {
            task: t.to_string(),
            base: rep.and_then(|r| r.success.base.clone()),
            actgaze: rep.and_then(|r| r.success.actgaze.clone()),
            p: rep.and_then(|r| r.p_values.actgaze_vs_base),
        });
    }
    let variant = |method: &str, column: String, rep: &Report, label: &str| {
        let base = label == BASE;
        let success = if base {
            &rep.success.base
        } else {
            &rep.success.actgaze
        };
        success.clone().map(|success| VariantCell {
            method: method.into(),
            column,
            success,
            // The base has no gaze head of its own (the report's head belongs to ActGaze).
            s_gt_gaze: if base { None } else { rep.s_gt.gaze_head },
            s_gt_attention: if base {
                rep.s_gt.base_attention
            } else {
                rep.s_gt.refined_attention
            },
        })
    };
    let mut ablation = Vec::new();
    for t in &r.ablation_tasks {
        if let Some(rep) = get(&Experiment::NoCf(*t)) {
            ablation.extend(variant("w/o CF supervision", t.to_string(), &rep, ACTGAZE));
        }
        if let Some(rep) = get(&Experiment::Joint(*t)) {
            ablation.extend(variant("w/o staged training", t.to_string(), &rep, ACTGAZE));
        }
        if let Some(rep) = main_reports.get(t) {
            ablation.extend(variant("ActGaze", t.to_string(), rep, ACTGAZE));
        }
    }
    let mut robustness = Vec::new();
    for c in &cfg.eval.conditions {
        let rep = if *c == Condition::Clean {
            main_reports.get(&r.robustness_task).cloned()
        } else {
            get(&Experiment::Robust(*c))
        };
        if let Some(rep) = rep {
            robustness.extend(variant("base", c.to_string(), &rep, BASE));
            robustness.extend(variant("ActGaze", c.to_string(), &rep, ACTGAZE));
        }
    }
    let mut rounds = Vec::new();
    let ft = main_reports.get(&r.refinement_task);
    rounds.push(RoundRow {
        round: 0,
        s_gt_gaze: None,
        s_gt_attention: ft.and_then(|r| r.s_gt.base_attention),
        success: ft.and_then(|r| r.success.base.clone()),
    });
    rounds.push(RoundRow {
        round: 1,
        s_gt_gaze: ft.and_then(|r| r.s_gt.gaze_head),
        s_gt_attention: ft.and_then(|r| r.s_gt.refined_attention),
        success: ft.and_then(|r| r.success.actgaze.clone()),
    });
    for k in 2..=r.rounds {
        let rep = get(&Experiment::Round(k));
        rounds.push(RoundRow {
            round: k,
            s_gt_gaze: rep.as_ref().and_then(|r| r.s_gt.gaze_head),
            s_gt_attention: rep.as_ref().and_then(|r| r.s_gt.refined_attention),
            success: rep.as_ref().and_then(|r| r.success.actgaze.clone()),
        });
    }
    // Table III: ActGaze and the base from the main run, the baselines from their own; the
    // paired tests from the per-episode records of both reports.
    let records = |rel: &str| -> Option<Vec<bool>> {
        let path = out.join(rel.replace(".json", "-records.json"));
        let r: Records = read_json(&path).ok()?;
        Some(r.episodes.get(ACTGAZE)?.iter().map(|o| o.success).collect())
    };
    let mut table3 = Vec::new();
    for t in &r.grounding_tasks {
        let main = main_reports.get(t);
        let actgaze = records(&Experiment::Main(*t).report_path(cfg));
        table3.push(GroundingRow {
            task: t.to_string(),
            method: "base".into(),
            success: main.and_then(|r| r.success.base.clone()),
            p_vs_actgaze: main.and_then(|r| r.p_values.actgaze_vs_base),
            s_gt_attention: main.and_then(|r| r.s_gt.base_attention),
        });
        for kind in [GroundingKind::Cot, GroundingKind::Implicit] {
            for labels in [BoxLabels::Detector, BoxLabels::Oracle] {
                let exp = Experiment::Grounding {
                    task: *t,
                    kind,
                    labels,
                };
                let rep = get(&exp);
                let ours = rep.as_ref().and_then(|_| records(&exp.report_path(cfg)));
                let p = match (&actgaze, &ours) {
                    (Some(a), Some(b)) if a.len() == b.len() => {
                        let (only_b, only_a) = discordant(b, a);
                        Some(mcnemar_exact(only_b, only_a))
                    }
                    _ => None,
                };
                table3.push(GroundingRow {
                    task: t.to_string(),
                    method: grounding_method_name(kind, labels),
                    success: rep.as_ref().and_then(|r| r.success.actgaze.clone()),
                    p_vs_actgaze: p,
                    s_gt_attention: rep.as_ref().and_then(|r| r.s_gt.refined_attention),
                });
            }
        }
        table3.push(GroundingRow {
            task: t.to_string(),
            method: "ActGaze".into(),
            success: main.and_then(|r| r.success.actgaze.clone()),
            p_vs_actgaze: None,
            s_gt_attention: main.and_then(|r| r.s_gt.refined_attention),
        });
    }
    let wall_s = done
        .iter()
        .filter_map(|id| {
            read_json::<Done>(&marker(out, id))
                .ok()
                .map(|d| (id.clone(), d.wall_s))
        })
        .collect();
    Combined {
        preset: cfg.name.clone(),
        done,
        pending,
        table1,
        table2,
        ablation,
        robustness,
        rounds,
        table3,
        sources,
        wall_s,
    }
}

fn pct(v: Option<f64>) -> String {
    v.map_or("—".into(), |v| format!("{:.2}", 100.0 * v))
}

fn cell(c: Option<&Success>) -> String {
    c.map_or("—".into(), |c| {
        format!(
            "{}/{} [{:.0}–{:.0}%]",
            c.successes,
            c.episodes,
            100.0 * c.ci95.0,
            100.0 * c.ci95.1
        )
    })
}

fn mean(values: impl Iterator<Item = Option<f64>>) -> Option<f64> {
    let v: Option<Vec<f64>> = values.collect();
    v.filter(|v| !v.is_empty())
        .map(|v| v.iter().sum::<f64>() / v.len() as f64)
}

fn rate(c: &Success) -> f64 {
    c.successes as f64 / c.episodes.max(1) as f64
}

/// The note under the ablation table of `reproduce.md`.
pub const ABLATION_NOTE: &str = "*w/o CF supervision* is an interpretation: the paper says only \
    \"train the gaze head only through the action objective\". Here the head's map rescales the \
    frozen policy's vision tokens (`tokens * N * g`, the identity for a uniform map) so that the \
    action loss can reach the head, one mechanism among others (`actgaze-train/src/stage2.rs`). \
    *w/o staged training* trains for as many policy steps as ActGaze took: Stage I's actual \
    steps plus Stage III's.\n\n";

/// The combined report as Markdown, tables shaped like the paper's.
pub fn to_markdown(c: &Combined) -> String {
    let mut s = format!(
        "# ActGaze reproduction on the simulator (preset `{}`)\n\n",
        c.preset
    );
    if !c.pending.is_empty() {
        s.push_str(&format!(
            "**Partial:** {} experiments not finished ({}); their cells show —.\n\n",
            c.pending.len(),
            c.pending.join(", ")
        ));
    }
    s.push_str("## Table I: S_GT (%) on held-out expert frames\n\n");
    let mut t1 = Table::new([
        "task",
        "base attention",
        "gaze head",
        "gaze head (paper loss, camera-mass weight 0)",
        "refined attention",
        "chance",
        "frames",
    ]);
    let value = |s: &SgtTable, k: usize| match k {
        3 => Some(s.chance),
        _ => s.maps()[k].1,
    };
    // The four maps' columns with the paper-loss head's after the gaze head's.
    let columns = |of: &dyn Fn(usize) -> Option<f64>, paper: Option<f64>| {
        let mut cells: Vec<String> = (0..4).map(|k| pct(of(k))).collect();
        cells.insert(2, pct(paper));
        cells
    };
    for row in &c.table1 {
        let mut cells = vec![row.task.to_string()];
        cells.extend(columns(
            &|k| row.s_gt.as_ref().and_then(|t| value(t, k)),
            row.gaze_head_paper_loss,
        ));
        cells.push(
            row.s_gt
                .as_ref()
                .map_or("—".into(), |t| t.frames.to_string()),
        );
        t1.row(cells);
    }
    let mut avg = vec!["**avg**".to_string()];
    avg.extend(columns(
        &|k| {
            mean(
                c.table1
                    .iter()
                    .map(|r| r.s_gt.as_ref().and_then(|t| value(t, k))),
            )
        },
        mean(c.table1.iter().map(|r| r.gaze_head_paper_loss)),
    ));
    t1.row(avg);
    s.push_str(&format!("{t1}\n"));
    s.push_str(
        "A config with a camera-mass term (`gaze.camera_mass_weight` > 0; 0, the paper's \
         loss, in the quick preset) adds it to the paper's Stage II loss; the paper-loss \
         column is then a head trained with weight 0 from the same Stage I policy, seeds and \
         steps (`literal-<task>`), scored on the same frames, and the head itself otherwise.\n\n",
    );

    s.push_str(
        "## Table II: closed-loop success, base against ActGaze (paired seeds, Wilson 95%)\n\n",
    );
    let mut t2 = Table::new(["task", "base", "ActGaze", "McNemar p"]);
    for row in &c.table2 {
        t2.row([
            row.task.to_string(),
            cell(row.base.as_ref()),
            cell(row.actgaze.as_ref()),
            row.p.map_or("—".into(), |p| format!("{p:.3}")),
        ]);
    }
    t2.row([
        "**avg**".to_string(),
        pct(mean(c.table2.iter().map(|r| r.base.as_ref().map(rate)))),
        pct(mean(c.table2.iter().map(|r| r.actgaze.as_ref().map(rate)))),
    ]);
    s.push_str(&format!("{t2}\n"));

    let table = |s: &mut String,
                 title: &str,
                 cells: &[VariantCell],
                 methods: &[&str],
                 columns: &[String]| {
        let header = std::iter::once("method".to_string())
            .chain(columns.iter().cloned())
            .chain(["avg".to_string(), "S_GT gaze / attention".to_string()]);
        let mut t = Table::new(header);
        for m in methods {
            let found: Vec<Option<&VariantCell>> = columns
                .iter()
                .map(|col| cells.iter().find(|v| v.method == *m && v.column == *col))
                .collect();
            let mut row = vec![m.to_string()];
            row.extend(found.iter().map(|f| cell(f.map(|v| &v.success))));
            row.push(pct(mean(found.iter().map(|f| f.map(|v| rate(&v.success))))));
            let sg: Vec<String> = found
                .iter()
                .map(|f| {
                    format!(
                        "{} / {}",
                        pct(f.and_then(|v| v.s_gt_gaze)),
                        pct(f.and_then(|v| v.s_gt_attention))
                    )
                })
                .collect();
            row.push(sg.join("; "));
            t.row(row);
        }
        s.push_str(&format!("## {title}\n\n{t}\n"));
    };
    let ablation_cols: Vec<String> =
        c.ablation
            .iter()
            .map(|v| v.column.clone())
            .fold(Vec::new(), |mut acc, col| {
                if !acc.contains(&col) {
                    acc.push(col);
                }
                acc
            });
    table(
        &mut s,
        "Ablation: closed-loop success",
        &c.ablation,
        &["w/o CF supervision", "w/o staged training", "ActGaze"],
        &ablation_cols,
    );
    s.push_str(ABLATION_NOTE);
    let robust_cols: Vec<String> =
        c.robustness
            .iter()
            .map(|v| v.column.clone())
            .fold(Vec::new(), |mut acc, col| {
                if !acc.contains(&col) {
                    acc.push(col);
                }
                acc
            });
    table(
        &mut s,
        "Robustness: closed-loop success under visual conditions",
        &c.robustness,
        &["base", "ActGaze"],
        &robust_cols,
    );
    s.push_str(
        "S_GT in each condition's column is scored on the held-out frames rendered under that \
         condition (the same expert episodes and ground-truth boxes as the clean frames; \
         distractors never count as relevant).\n\n",
    );
    s.push_str("## Iterative refinement: S_GT (%) and success per round\n\n");
    let mut rounds = Table::new(["round", "S_GT gaze", "S_GT attention", "success"]);
    for r in &c.rounds {
        rounds.row([
            r.round.to_string(),
            pct(r.s_gt_gaze),
            pct(r.s_gt_attention),
            cell(r.success.as_ref()),
        ]);
    }
    s.push_str(&rounds.to_string());
    s.push_str("\nRound 0 is the base policy, round 1 the standard ActGaze run; S_GT attention is the round's policy attention.\n\n");
    table3_markdown(&mut s, &c.table3);
    s.push_str("## Sources\n\n");
    for (id, src) in &c.sources {
        let wall = c
            .wall_s
            .get(id)
            .map_or(String::new(), |w| format!(" ({w:.0} s)"));
        s.push_str(&format!("- {id}: `{src}`{wall}\n"));
    }
    s
}

/// Table III: per method, success per task (Wilson 95 %) and its mean, then the paired tests
/// against ActGaze and the S_GT of each method's attention.
fn table3_markdown(s: &mut String, rows: &[GroundingRow]) {
    if rows.is_empty() {
        return;
    }
    let mut tasks: Vec<&str> = Vec::new();
    let mut methods: Vec<&str> = Vec::new();
    for r in rows {
        if !tasks.contains(&r.task.as_str()) {
            tasks.push(&r.task);
        }
        if !methods.contains(&r.method.as_str()) {
            methods.push(&r.method);
        }
    }
    let find = |m: &str, t: &str| rows.iter().find(|r| r.method == m && r.task == t);
    let header = std::iter::once("method".to_string())
        .chain(tasks.iter().map(|t| t.to_string()))
        .chain(std::iter::once("avg (%)".to_string()));
    let mut success = Table::new(header);
    let header = std::iter::once("method".to_string()).chain(
        tasks
            .iter()
            .flat_map(|t| [format!("{t}: p"), format!("{t}: S_GT")]),
    );
    let mut tests = Table::new(header);
    for m in &methods {
        let found: Vec<Option<&GroundingRow>> = tasks.iter().map(|t| find(m, t)).collect();
        let mut row = vec![m.to_string()];
        row.extend(
            found
                .iter()
                .map(|f| cell(f.and_then(|r| r.success.as_ref()))),
        );
        row.push(pct(mean(
            found
                .iter()
                .map(|f| f.and_then(|r| r.success.as_ref()).map(rate)),
        )));
        success.row(row);
        let mut row = vec![m.to_string()];
        for r in &found {
            row.push(
                r.and_then(|r| r.p_vs_actgaze)
                    .map_or("—".into(), |p| format!("{p:.3}")),
            );
            row.push(pct(r.and_then(|r| r.s_gt_attention)));
        }
        tests.row(row);
    }
    s.push_str(&format!(
        "## Table III: ActGaze against the visual-grounding baselines (closed-loop success, \
         paired seeds, Wilson 95%)\n\n{success}"
    ));
    s.push_str(&format!(
        "\nExact McNemar p against ActGaze on the same seeds, and S_GT (%) of each policy's \
         attention:\n\n{tests}"
    ));
    s.push_str(
        "\nEach baseline starts from the task's Stage I policy and trains for Stage III's steps on Stage III's batches; its boxes are the object-level boxes of the two objects the instruction names, through the detector-noise model (`grounding.detector`) or exact (oracle).\n\n",
    );
}

/// Writes `reproduce.json` and `reproduce.md` from what has finished; returns their paths
/// (Markdown, JSON).
///
/// # Errors
/// Write errors naming the file.
pub fn write_combined(cfg: &ExperimentConfig, out: &Path) -> Result<(PathBuf, PathBuf)> {
    let c = combine(cfg, out);
    let (md, json) = (out.join("reproduce.md"), out.join("reproduce.json"));
    write_json(&json, &c)?;
    atomic_write(&md, to_markdown(&c).as_bytes())?;
    Ok((md, json))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::report::{Checkpoints, PValues, REPORT_SCHEMA, SuccessTable};

    fn config() -> ExperimentConfig {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/smoke.toml");
        ExperimentConfig::load(&path).expect("smoke preset")
    }

    fn report(task: &str, gaze_head: f64) -> Report {
        Report {
            schema: REPORT_SCHEMA,
            task: task.into(),
            condition: Condition::Clean,
            episodes: 0,
            seeds: vec![],
            s_gt: SgtTable {
                base_attention: Some(0.2),
                gaze_head: Some(gaze_head),
                refined_attention: None,
                teacher_dense: None,
                teacher_sampled: None,
                chance: 0.05,
                frames: 6,
            },
            success: SuccessTable::default(),
            p_values: PValues::default(),
            steps: BTreeMap::new(),
            checkpoints: Checkpoints::default(),
            failures: Default::default(),
            stage1_convergence: None,
            method: Default::default(),
            execute_steps: None,
            teacher: None,
            pretrain_targets: None,
            wall_s: 0.0,
            backend: "test".into(),
        }
    }

    fn finish(cfg: &ExperimentConfig, out: &Path, exp: &Experiment, r: &Report) {
        write_json(&out.join(exp.report_path(cfg)), r).expect("report");
        let done = Done {
            id: exp.id(),
            wall_s: 1.0,
            backend: "test".into(),
        };
        write_json(&marker(out, &exp.id()), &done).expect("marker");
    }

    #[test]
    fn table1_carries_the_paper_loss_head_beside_the_default_one() {
        let cfg = config();
        assert!(cfg.gaze.camera_mass_weight > 0.0);
        let all = plan(&cfg);
        for t in &cfg.tasks {
            assert!(all.contains(&Experiment::Literal(*t)), "{t}");
            // It reads the main run's Stage I, as the joint ablation reads its step count.
            assert_eq!(Experiment::Literal(*t).deps(&cfg), [format!("main-{t}")]);
            assert_eq!(Experiment::Joint(*t).deps(&cfg), [format!("main-{t}")]);
        }
        assert_eq!(literal_config(&cfg).gaze.camera_mass_weight, 0.0);
        assert_eq!(
            ExperimentConfig {
                gaze: cfg.gaze.clone(),
                ..literal_config(&cfg)
            },
            cfg,
            "the literal run differs in the camera-mass weight alone"
        );

        let out = std::env::temp_dir().join(format!("actgaze-table1-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&out);
        let straw = TaskName::Straw;
        finish(&cfg, &out, &Experiment::Main(straw), &report("straw", 0.30));
        finish(
            &cfg,
            &out,
            &Experiment::Literal(straw),
            &report("straw", 0.25),
        );
        let c = combine(&cfg, &out);
        let row = &c.table1[0];
        assert_eq!(row.task, "straw");
        assert_eq!(row.s_gt.as_ref().and_then(|s| s.gaze_head), Some(0.30));
        assert_eq!(row.gaze_head_paper_loss, Some(0.25));
        assert_eq!(c.sources["literal-straw"], "literal-straw/report.json");
        assert!(
            c.table1[1..]
                .iter()
                .all(|r| r.gaze_head_paper_loss.is_none())
        );
        let md = to_markdown(&c);
        assert!(
            md.contains("| gaze head | gaze head (paper loss, camera-mass weight 0) | refined"),
            "{md}"
        );
        assert!(
            md.contains("| straw | 20.00 | 30.00 | 25.00 | — | 5.00 | 6 |"),
            "{md}"
        );
        assert!(md.contains(ABLATION_NOTE), "{md}");

        // With the weight at 0 already, the default head is the paper's: no extra experiment.
        let mut paper = cfg.clone();
        paper.gaze.camera_mass_weight = 0.0;
        assert!(
            !plan(&paper)
                .iter()
                .any(|e| matches!(e, Experiment::Literal(_)))
        );
        let c = combine(&paper, &out);
        assert_eq!(c.table1[0].gaze_head_paper_loss, Some(0.30));

        // A reproduce.json written before the column existed still loads.
        let mut raw = serde_json::to_value(&c).expect("json");
        raw["table1"][0]
            .as_object_mut()
            .expect("row")
            .remove("gaze_head_paper_loss");
        let old: Combined = serde_json::from_value(raw).expect("old reproduce.json");
        assert_eq!(old.table1[0].gaze_head_paper_loss, None);
        std::fs::remove_dir_all(&out).ok();
    }
}
