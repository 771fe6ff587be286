//! [`combine()`]: the finished experiments' reports gathered into the tables of
//! `reproduce.json` ([`Combined`]), one function per table.

use std::collections::BTreeMap;
use std::path::Path;

use actgaze_core::config::{BoxLabels, GroundingKind};
use actgaze_core::run::read_json;
use actgaze_core::{Condition, ExperimentConfig, TaskName};
use serde::{Deserialize, Serialize};

use super::plan::{Done, Experiment, is_done, marker, plan};
use crate::report::{ACTGAZE, BASE, Records, Report, SgtTable, Success};
use crate::stats::{discordant, mcnemar_exact};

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

/// Table III's method names, in the table's order.
pub fn grounding_method_name(kind: GroundingKind, labels: BoxLabels) -> String {
    format!("{} ({} boxes)", kind.title(), labels.as_str())
}

/// The reports of the finished experiments, read on demand, and the file behind each one read.
struct Reports<'a> {
    cfg: &'a ExperimentConfig,
    out: &'a Path,
    /// The report file of each experiment read, relative to the output directory.
    sources: BTreeMap<String, String>,
}

impl Reports<'_> {
    /// The report of `exp` when the experiment has finished and its report reads.
    fn get(&mut self, exp: &Experiment) -> Option<Report> {
        let id = exp.id();
        if !is_done(self.out, &id) {
            return None;
        }
        let rel = exp.report_path(self.cfg);
        let r = read_json(&self.out.join(&rel)).ok()?;
        self.sources.insert(id, rel);
        Some(r)
    }

    /// The `main-<task>` report of every task the tables name that has one: the config's
    /// tasks, then the ablation, robustness, refinement and grounding tasks.
    fn mains(&mut self) -> BTreeMap<TaskName, Report> {
        let r = &self.cfg.reproduce;
        let mut tasks: Vec<TaskName> = self.cfg.tasks.clone();
        for t in r
            .ablation_tasks
            .iter()
            .chain([&r.robustness_task, &r.refinement_task])
            .chain(&r.grounding_tasks)
        {
            if !tasks.contains(t) {
                tasks.push(*t);
            }
        }
        tasks
            .into_iter()
            .filter_map(|t| Some((t, self.get(&Experiment::Main(t))?)))
            .collect()
    }

    /// ActGaze's per-episode successes in the records beside the report `rel`.
    fn actgaze_episodes(&self, rel: &str) -> Option<Vec<bool>> {
        let path = self.out.join(rel.replace(".json", "-records.json"));
        let r: Records = read_json(&path).ok()?;
        Some(r.episodes.get(ACTGAZE)?.iter().map(|o| o.success).collect())
    }
}

/// Builds the combined tables from the finished experiments' reports.
pub fn combine(cfg: &ExperimentConfig, out: &Path) -> Combined {
    let (done, pending): (Vec<String>, Vec<String>) = plan(cfg)
        .iter()
        .map(Experiment::id)
        .partition(|id| is_done(out, id));
    let mut reports = Reports {
        cfg,
        out,
        sources: BTreeMap::new(),
    };
    let mains = reports.mains();
    let table1 = table1(&mut reports, &mains);
    let table2 = table2(cfg, &mains);
    let ablation = ablation(&mut reports, &mains);
    let robustness = robustness(&mut reports, &mains);
    let rounds = rounds(&mut reports, &mains);
    let table3 = cfg
        .reproduce
        .grounding_tasks
        .iter()
        .flat_map(|t| table3_rows(&mut reports, mains.get(t), *t))
        .collect();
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
        sources: reports.sources,
        wall_s,
    }
}

/// Table I: per task, S_GT of the main run's maps, and of the paper-loss head (the main run's
/// own head when the config's camera-mass weight is 0 already, `literal-<task>`'s otherwise).
fn table1(reports: &mut Reports<'_>, mains: &BTreeMap<TaskName, Report>) -> Vec<SgtRow> {
    let cfg = reports.cfg;
    cfg.tasks
        .iter()
        .map(|t| {
            let rep = mains.get(t);
            let gaze_head_paper_loss = if cfg.gaze.camera_mass_weight == 0.0 {
                rep.and_then(|r| r.s_gt.gaze_head)
            } else {
                reports
                    .get(&Experiment::Literal(*t))
                    .and_then(|r| r.s_gt.gaze_head)
            };
            SgtRow {
                task: t.to_string(),
                s_gt: rep.map(|r| r.s_gt.clone()),
                gaze_head_paper_loss,
            }
        })
        .collect()
}

/// Table II: per task, the main run's success of base and ActGaze and their paired test.
fn table2(cfg: &ExperimentConfig, mains: &BTreeMap<TaskName, Report>) -> Vec<SuccessRow> {
    cfg.tasks
        .iter()
        .map(|t| {
            let rep = mains.get(t);
            SuccessRow {
                task: t.to_string(),
                base: rep.and_then(|r| r.success.base.clone()),
                actgaze: rep.and_then(|r| r.success.actgaze.clone()),
                p: rep.and_then(|r| r.p_values.actgaze_vs_base),
            }
        })
        .collect()
}

/// The cell of `method` in `column` from the `label` (`base` or `actgaze`) rows of `rep`;
/// none when the report has no such success row.
fn variant(method: &str, column: String, rep: &Report, label: &str) -> Option<VariantCell> {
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
}

/// The ablation cells: per ablation task, ActGaze of `nocf-<task>`, `joint-<task>` and
/// `main-<task>`.
fn ablation(reports: &mut Reports<'_>, mains: &BTreeMap<TaskName, Report>) -> Vec<VariantCell> {
    let mut cells = Vec::new();
    for t in &reports.cfg.reproduce.ablation_tasks {
        if let Some(rep) = reports.get(&Experiment::NoCf(*t)) {
            cells.extend(variant("w/o CF supervision", t.to_string(), &rep, ACTGAZE));
        }
        if let Some(rep) = reports.get(&Experiment::Joint(*t)) {
            cells.extend(variant("w/o staged training", t.to_string(), &rep, ACTGAZE));
        }
        if let Some(rep) = mains.get(t) {
            cells.extend(variant("ActGaze", t.to_string(), rep, ACTGAZE));
        }
    }
    cells
}

/// The robustness cells: per condition, base and ActGaze of the robustness task (its main
/// run's report when clean, `robust-<condition>`'s otherwise).
fn robustness(reports: &mut Reports<'_>, mains: &BTreeMap<TaskName, Report>) -> Vec<VariantCell> {
    let cfg = reports.cfg;
    let mut cells = Vec::new();
    for c in &cfg.eval.conditions {
        let rep = if *c == Condition::Clean {
            mains.get(&cfg.reproduce.robustness_task).cloned()
        } else {
            reports.get(&Experiment::Robust(*c))
        };
        if let Some(rep) = rep {
            cells.extend(variant("base", c.to_string(), &rep, BASE));
            cells.extend(variant("ActGaze", c.to_string(), &rep, ACTGAZE));
        }
    }
    cells
}

/// The refinement rounds: round 0 the refinement task's base, round 1 its main run's ActGaze,
/// round `k >= 2` from `round-<k>`'s report.
fn rounds(reports: &mut Reports<'_>, mains: &BTreeMap<TaskName, Report>) -> Vec<RoundRow> {
    let r = &reports.cfg.reproduce;
    let ft = mains.get(&r.refinement_task);
    let mut rounds = vec![
        RoundRow {
            round: 0,
            s_gt_gaze: None,
            s_gt_attention: ft.and_then(|r| r.s_gt.base_attention),
            success: ft.and_then(|r| r.success.base.clone()),
        },
        RoundRow {
            round: 1,
            s_gt_gaze: ft.and_then(|r| r.s_gt.gaze_head),
            s_gt_attention: ft.and_then(|r| r.s_gt.refined_attention),
            success: ft.and_then(|r| r.success.actgaze.clone()),
        },
    ];
    for k in 2..=r.rounds {
        let rep = reports.get(&Experiment::Round(k));
        rounds.push(RoundRow {
            round: k,
            s_gt_gaze: rep.as_ref().and_then(|r| r.s_gt.gaze_head),
            s_gt_attention: rep.as_ref().and_then(|r| r.s_gt.refined_attention),
            success: rep.as_ref().and_then(|r| r.success.actgaze.clone()),
        });
    }
    rounds
}

/// Table III's rows of `task`: the base and ActGaze from its main run `main`, each baseline
/// from its own run between them, with the paired test against ActGaze from the per-episode
/// records of both reports.
fn table3_rows(
    reports: &mut Reports<'_>,
    main: Option<&Report>,
    task: TaskName,
) -> Vec<GroundingRow> {
    let actgaze = reports.actgaze_episodes(&Experiment::Main(task).report_path(reports.cfg));
    let mut rows = vec![GroundingRow {
        task: task.to_string(),
        method: "base".into(),
        success: main.and_then(|r| r.success.base.clone()),
        p_vs_actgaze: main.and_then(|r| r.p_values.actgaze_vs_base),
        s_gt_attention: main.and_then(|r| r.s_gt.base_attention),
    }];
    for kind in [GroundingKind::Cot, GroundingKind::Implicit] {
        for labels in [BoxLabels::Detector, BoxLabels::Oracle] {
            let exp = Experiment::Grounding { task, kind, labels };
            let rep = reports.get(&exp);
            let ours = rep
                .as_ref()
                .and_then(|_| reports.actgaze_episodes(&exp.report_path(reports.cfg)));
            let p = match (&actgaze, &ours) {
                (Some(a), Some(b)) if a.len() == b.len() => {
                    let (only_b, only_a) = discordant(b, a);
                    Some(mcnemar_exact(only_b, only_a))
                }
                _ => None,
            };
            rows.push(GroundingRow {
                task: task.to_string(),
                method: grounding_method_name(kind, labels),
                success: rep.as_ref().and_then(|r| r.success.actgaze.clone()),
                p_vs_actgaze: p,
                s_gt_attention: rep.as_ref().and_then(|r| r.s_gt.refined_attention),
            });
        }
    }
    rows.push(GroundingRow {
        task: task.to_string(),
        method: "ActGaze".into(),
        success: main.and_then(|r| r.success.actgaze.clone()),
        p_vs_actgaze: None,
        s_gt_attention: main.and_then(|r| r.s_gt.refined_attention),
    });
    rows
}
