//! The run report: `report.json`, `report.md` (S_GT, success, and the failure table: how each
//! method's episodes ended, how close they came at contact, how far they got),
//! `report-records.json` (every per-episode and per-frame record, from which each number of the
//! report can be recomputed), `report-contact.svg` (each method's closest lateral error at
//! contact against the capture range, [`crate::plot::contact_svg`]) and heatmap PNGs. A report
//! under another stem (`report-2`, ...) names all of its files after that stem.
//!
//! `report.json` schema (version [`REPORT_SCHEMA`]):
//!
//! | field | meaning |
//! |---|---|
//! | `schema` | this version |
//! | `task`, `condition`, `episodes`, `seeds` | the closed-loop episodes every method met |
//! | `s_gt` | `{base_attention, gaze_head, refined_attention, teacher_dense, teacher_sampled, chance, frames}` (missing stages omitted; the teacher's two from the run's `teacher.json`, measured after Stage II on clean S_GT frames, see [`actgaze_core::teacher`]) |
//! | `teacher` | the run's whole `teacher.json` (the teacher's ceiling: dense and sampled S_GT, both estimators, split-half agreement, the share of views whose sampled blocks held a relevant one), on clean reports only |
//! | `pretrain_targets` | what the perception pretraining located (`objects`, `task_parts`, `none`; `[pretrain] targets`, `none` when it was off) |
//! | `success` | `{method: {successes, episodes, ci95: [lo, hi]}}` for `base` and `actgaze` |
//! | `p_values` | `{"actgaze_vs_base": exact McNemar p}` |
//! | `steps` | optimization steps per stage (`stage1`, `stage2`, `base`, `stage3`, and any other checkpoint evaluated) |
//! | `checkpoints` | the checkpoint behind each method (`base`, `gaze_head` as `head on policy`, `actgaze`) |
//! | `stage1_convergence` | Stage I's convergence: `{eps_act, steps, step_cap, reached_eps_act, final_val_loss, slope_per_1000, fit_points, projected_drop, not_converged}` from `metrics.jsonl` (the slope over the last fifth of the validation curve, per 1000 steps; [`actgaze_core::convergence`]), or from the `stage1` checkpoint's trainer state without a slope when the run's Stage I was copied from another run; absent without a `stage1` checkpoint and in older reports |
//! | `failures` | `{capture: {lateral_mm, lateral_mm_span, yaw_deg}, methods: {method: {episodes, outcomes: {success, never_reached_grasp, ...}, furthest_phase: {approach, ...}, touched, contact: {median_mm, p90_mm, median_yaw_deg}}}}`, see [`Failures`] |
//! | `wall_s`, `backend` | evaluation wall time, backend name |

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use actgaze_core::config::Method;
use actgaze_core::convergence::Convergence;
use actgaze_core::run::{RunLayout, read_json, write_json};
use actgaze_core::teacher::TeacherCeiling;
use actgaze_core::{Condition, ExperimentConfig, Stage, TaskName};
use actgaze_gaze::load_gaze_head;
use actgaze_policy::{Policy, load_checkpoint, read_meta};
use actgaze_sim::EpisodeOutcome;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::closed_loop::evaluate;
use crate::error::{EvalError, Result};
use crate::failures::{CaptureRange, Failures, lateral_errors_mm};
use crate::heatmap::write_sheet;
use crate::markdown::Table;
use crate::plot::{ContactRow, contact_svg};
use crate::sgt::{
    Reader, SgtFrame, SgtRecord, attention_maps, gaze_maps, recompute, score, sgt_frames,
};
use crate::stats::{discordant, mcnemar_exact, wilson95};

/// Version of the report schema.
pub const REPORT_SCHEMA: u32 = 1;

/// Success of one method.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Success {
    /// Successful episodes.
    pub successes: usize,
    /// Episodes.
    pub episodes: usize,
    /// Wilson 95% interval.
    pub ci95: (f64, f64),
}

/// The label of the base policy's success row and episode records.
pub const BASE: &str = "base";
/// The label of ActGaze's (the refined policy's) success row and episode records.
pub const ACTGAZE: &str = "actgaze";

/// `report.json`'s `s_gt`: S_GT of the three maps on the held-out expert frames, and the chance
/// level (a uniform map) on the same frames. A map the run does not have is absent.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SgtTable {
    /// The base policy's action-to-vision attention.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_attention: Option<f64>,
    /// The gaze head's map.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gaze_head: Option<f64>,
    /// The refined (ActGaze) policy's attention.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refined_attention: Option<f64>,
    /// The dense teacher map `w * q` (every block of every view intervened on): the ceiling of
    /// what Stage II's targets hold ([`actgaze_core::teacher::TeacherCeiling::dense`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher_dense: Option<f64>,
    /// The targets Stage II trains on (`K` sampled blocks per view, `M` draws).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher_sampled: Option<f64>,
    /// S_GT of the uniform map.
    pub chance: f64,
    /// Frames scored (reports before this type wrote it as a float).
    #[serde(deserialize_with = "count")]
    pub frames: usize,
}

impl SgtTable {
    /// The three maps by their `report.json` names, in table order.
    pub fn maps(&self) -> [(&'static str, Option<f64>); 3] {
        [
            ("base_attention", self.base_attention),
            ("gaze_head", self.gaze_head),
            ("refined_attention", self.refined_attention),
        ]
    }
}

fn count<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<usize, D::Error> {
    let v = f64::deserialize(d)?;
    if v >= 0.0 && v.fract() == 0.0 && v <= usize::MAX as f64 {
        Ok(v as usize)
    } else {
        Err(serde::de::Error::custom(format!(
            "{v} is not a count of frames"
        )))
    }
}

/// `report.json`'s `success`: closed-loop success of the base policy and of ActGaze on the same
/// seeds (a method the report leaves out is absent).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SuccessTable {
    /// ActGaze.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actgaze: Option<Success>,
    /// The base policy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base: Option<Success>,
}

impl SuccessTable {
    /// The rows present, by label (`actgaze`, then `base`).
    pub fn rows(&self) -> Vec<(&'static str, &Success)> {
        [(ACTGAZE, &self.actgaze), (BASE, &self.base)]
            .into_iter()
            .filter_map(|(k, v)| Some((k, v.as_ref()?)))
            .collect()
    }
}

/// `report.json`'s `p_values`: paired tests on the same seeds.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct PValues {
    /// Exact McNemar p of ActGaze against the base policy.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actgaze_vs_base: Option<f64>,
}

/// `report.json`'s `checkpoints`: the checkpoint behind each method.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Checkpoints {
    /// Behind `base_attention` and the base success row.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base: Option<String>,
    /// The gaze head, as `head on policy`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gaze_head: Option<String>,
    /// Behind `refined_attention` and the ActGaze success row.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actgaze: Option<String>,
}

impl Checkpoints {
    fn is_empty(&self) -> bool {
        self == &Checkpoints::default()
    }
}

/// `report.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// [`REPORT_SCHEMA`].
    pub schema: u32,
    /// Task.
    pub task: String,
    /// Condition of the closed-loop episodes.
    pub condition: Condition,
    /// Closed-loop episodes per method.
    pub episodes: usize,
    /// Their seeds.
    pub seeds: Vec<u64>,
    /// S_GT per map, with the chance level and the frame count.
    pub s_gt: SgtTable,
    /// Success per method.
    pub success: SuccessTable,
    /// Paired tests.
    pub p_values: PValues,
    /// Optimization steps per stage.
    pub steps: BTreeMap<String, usize>,
    /// The checkpoint behind each method (`base`, `gaze_head` as `head on policy`, `actgaze`).
    #[serde(default)]
    pub checkpoints: Checkpoints,
    /// How each method's episodes ended (empty in reports written before it existed).
    #[serde(default)]
    pub failures: Failures,
    /// The method behind the `actgaze` rows and `refined_attention`: ActGaze, or the grounding
    /// baseline that took its place (reports written before it existed are ActGaze's).
    #[serde(default)]
    pub method: Method,
    /// Stage I's convergence (absent when the run holds no Stage I, and in reports written
    /// before it existed).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stage1_convergence: Option<Convergence>,
    /// Actions executed per chunk when the evaluation overrode the checkpoints'
    /// `policy.execute_steps` ([`Methods::execute_steps`]); absent when it did not.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub execute_steps: Option<usize>,
    /// The run's teacher's ceiling (`teacher.json`), on reports of its condition; absent when
    /// the run measured none and in older reports.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher: Option<TeacherCeiling>,
    /// What the perception pretraining located ([`pretrain_targets`]); absent in older reports.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pretrain_targets: Option<String>,
    /// Wall time of the evaluation, seconds.
    pub wall_s: f64,
    /// Backend.
    pub backend: String,
}

/// What a run's perception pretraining located: `[pretrain] targets`, or `none` when it did not
/// run (`steps = 0`).
pub fn pretrain_targets(cfg: &ExperimentConfig) -> &'static str {
    if cfg.pretrain.optim.steps == 0 {
        "none"
    } else {
        cfg.pretrain.targets.as_str()
    }
}

/// Which checkpoints of a run the report evaluates.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Methods {
    /// The policy behind `base_attention` and the `base` success row.
    pub base: Option<String>,
    /// The gaze head and the (frozen) policy whose vision tokens and context it reads.
    pub gaze: Option<(String, String)>,
    /// The refined policy behind `refined_attention` and the `actgaze` success row.
    pub refined: Option<String>,
    /// Leave out the base's closed-loop episodes (its S_GT is still computed), when another
    /// report already holds them on the same seeds.
    pub skip_base_episodes: bool,
    /// The method behind `refined`: ActGaze, or a grounding baseline (Table III) whose policy
    /// then fills the `actgaze` rows of the report under its own name in `report.md`.
    pub method: Method,
    /// Actions executed per chunk in the closed-loop episodes, instead of each checkpoint's
    /// `policy.execute_steps` (`cargo xtask eval --execute-steps`).
    pub execute_steps: Option<usize>,
}

impl Methods {
    /// Every checkpoint these methods read.
    pub fn checkpoints(&self) -> Vec<&str> {
        let mut names: Vec<&str> = self.base.as_deref().into_iter().collect();
        if let Some((head, policy)) = &self.gaze {
            names.extend([head.as_str(), policy.as_str()]);
        }
        names.extend(self.refined.as_deref());
        names
    }

    /// The standard pipeline's checkpoints that `run_dir` holds: base `base` (or `stage1` before
    /// Stage III), gaze `gaze` on `stage1`, refined `stage3`. When the run's config names a
    /// grounding baseline as its `method`, the refined policy is that baseline's (`cot`,
    /// `implicit-oracle`, ...) and there is no gaze head.
    pub fn standard(run_dir: &Path) -> Methods {
        let run = RunLayout::new(run_dir);
        let have = |n: &str| run.checkpoint_meta(n).is_file();
        let base = Some(if have("base") { "base" } else { "stage1" }.into());
        let cfg = ExperimentConfig::load(&run.config()).ok();
        if let Some(cfg) = cfg.filter(|c| c.method.grounding().is_some()) {
            let kind = cfg
                .method
                .grounding()
                .expect("filtered on a grounding method");
            let stage = Stage::Grounding {
                kind,
                labels: cfg.grounding.labels,
            };
            return Methods {
                base,
                gaze: None,
                refined: have(&stage.output()).then(|| stage.output()),
                skip_base_episodes: false,
                method: cfg.method,
                execute_steps: None,
            };
        }
        Methods {
            base,
            gaze: have("gaze").then(|| ("gaze".into(), "stage1".into())),
            refined: have("stage3").then(|| "stage3".into()),
            skip_base_episodes: false,
            method: Method::Actgaze,
            execute_steps: None,
        }
    }
}

/// `report-records.json`: everything the report's numbers are computed from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Records {
    /// Per-method closed-loop outcomes, in seed order.
    pub episodes: BTreeMap<String, Vec<EpisodeOutcome>>,
    /// Per-frame S_GT records.
    pub frames: Vec<SgtRecord>,
    /// The run's teacher's ceiling (`teacher.json`) when the report is on its condition.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher: Option<TeacherCeiling>,
}

/// Numbers of a report recomputed from its records: `(s_gt, success, p_values)`.
pub fn recompute_from_records(r: &Records) -> (SgtTable, SuccessTable, PValues) {
    let scores = recompute(&r.frames);
    let map = |name: &str| scores.methods.get(name).map(|&v| f64::from(v));
    let s_gt = SgtTable {
        base_attention: map("base_attention"),
        gaze_head: map("gaze_head"),
        refined_attention: map("refined_attention"),
        teacher_dense: r.teacher.as_ref().map(|t| t.dense),
        teacher_sampled: r.teacher.as_ref().map(|t| t.sampled),
        chance: f64::from(scores.chance),
        frames: scores.frames,
    };
    let success_of = |label: &str| {
        r.episodes.get(label).map(|o| {
            let n = o.iter().filter(|e| e.success).count();
            Success {
                successes: n,
                episodes: o.len(),
                ci95: wilson95(n, o.len()),
            }
        })
    };
    let success = SuccessTable {
        actgaze: success_of(ACTGAZE),
        base: success_of(BASE),
    };
    let mut p_values = PValues::default();
    if let (Some(a), Some(b)) = (r.episodes.get(ACTGAZE), r.episodes.get(BASE)) {
        let sa: Vec<bool> = a.iter().map(|o| o.success).collect();
        let sb: Vec<bool> = b.iter().map(|o| o.success).collect();
        let (only_a, only_b) = discordant(&sa, &sb);
        p_values.actgaze_vs_base = Some(mcnemar_exact(only_a, only_b));
    }
    (s_gt, success, p_values)
}

/// The row label of a map on the heatmap sheets.
fn map_label(name: &str) -> &'static str {
    match name {
        "base_attention" => "base attention",
        "gaze_head" => "gaze head",
        "refined_attention" => "ActGaze attention",
        _ => "map",
    }
}

/// The trainer state's field `key` of checkpoint `name` (`step`, `val_loss`).
fn trainer_field(run: &RunLayout, name: &str, key: &str) -> Option<serde_json::Value> {
    let meta = run.checkpoint_meta(name);
    let value: serde_json::Value = read_json(&meta).ok()?;
    value.get("extra")?.get("trainer")?.get(key).cloned()
}

fn steps_of(run: &RunLayout, name: &str) -> Option<usize> {
    trainer_field(run, name, "step")?
        .as_u64()
        .map(|s| s as usize)
}

/// Stage I's convergence in `run`: from the validation curve of its `metrics.jsonl`, or, when
/// Stage I was trained in another run and copied here, from the `stage1` checkpoint's trainer
/// state (steps and final validation loss, no slope); `None` without a `stage1` checkpoint.
pub fn stage1_convergence(run: &RunLayout, cfg: &ExperimentConfig) -> Option<Convergence> {
    let (eps, cap) = (cfg.stage1.eps_act, cfg.stage1.optim.steps);
    if !run.checkpoint_meta(actgaze_core::stage::STAGE1).is_file() {
        return None;
    }
    Convergence::of_run(run, eps, cap).or_else(|| {
        let steps = steps_of(run, actgaze_core::stage::STAGE1)?;
        let val = trainer_field(run, actgaze_core::stage::STAGE1, "val_loss")?.as_f64()?;
        Some(Convergence::from_final(steps, val, eps, cap))
    })
}

/// Evaluates a trained run: S_GT of base attention (the `base` policy, or `stage1` when there
/// is no base), the gaze head and the refined attention (`stage3`) on held-out expert frames
/// rendered under `condition` (the same frames and ground-truth masks under every condition),
/// closed-loop success of base and ActGaze on `seeds` under `condition`, and Stage I's
/// convergence ([`stage1_convergence`]). Writes the report files under
/// `stem` (`report` gives `report.json`, `report.md`, `report-records.json`) and heatmaps.
///
/// A failed evaluation leaves nothing behind: the empty `<stem>-heatmaps/` that [`free_stem`]
/// reserved is removed again ([`release_stem`]).
///
/// # Errors
/// [`EvalError::Run`] when the run lacks the Stage I policy; checkpoint, simulator, policy and
/// write errors.
pub fn evaluate_and_report(
    run_dir: &Path,
    stem: &str,
    condition: Condition,
    seeds: &[u64],
    methods: &Methods,
    device: &Device,
    backend: &str,
) -> Result<(Report, PathBuf)> {
    evaluate_into(run_dir, stem, condition, seeds, methods, device, backend)
        .inspect_err(|_| release_stem(run_dir, stem))
}

/// The body of [`evaluate_and_report`].
fn evaluate_into(
    run_dir: &Path,
    stem: &str,
    condition: Condition,
    seeds: &[u64],
    methods: &Methods,
    device: &Device,
    backend: &str,
) -> Result<(Report, PathBuf)> {
    let started = Instant::now();
    let run = RunLayout::new(run_dir);
    let cfg = ExperimentConfig::load(&run.config())?;
    let ev = Evaluation {
        run,
        cfg,
        condition,
        seeds,
        methods,
        device,
    };
    let meta = read_meta(&ev.run.checkpoint_meta(ev.first_policy()?))?;
    let reader = Reader {
        tokenizer: &meta.tokenizer,
        norm: &meta.norm,
        device,
    };

    // S_GT on held-out expert frames (seeds above the closed-loop range), rendered under the
    // report's condition.
    let cfg = &ev.cfg;
    let sgt_seeds = actgaze_sim::sgt_seeds(cfg.eval.seed_start, cfg.eval.sgt_episodes);
    let frames = sgt_frames(
        cfg.task,
        condition,
        &cfg.sim,
        &sgt_seeds,
        cfg.eval.sgt_frames_per_episode,
    )?;
    let maps = ev.maps(&reader, &frames)?;
    let (_, frame_records) = score(&frames, &maps)?;
    let heat_dir = run_dir.join(format!("{stem}-heatmaps"));
    write_heatmaps(&heat_dir, cfg.task, &frames, &maps)?;

    let episodes = ev.episodes()?;
    let records = Records {
        episodes,
        frames: frame_records,
        teacher: TeacherCeiling::read(run_dir)?.filter(|t| t.condition == condition),
    };
    let report = ev.report(&records, started, backend);
    let paths = write_report(run_dir, stem, &report, &records)?;
    Ok((report, paths.json))
}

/// Maps by their `report.json` names (`base_attention`, ...), one per S_GT frame.
type NamedMaps = Vec<(&'static str, Vec<Vec<f32>>)>;

/// One evaluation of a run: its config, the checkpoints evaluated, and the condition and seeds
/// of the closed-loop episodes.
struct Evaluation<'a> {
    run: RunLayout,
    cfg: ExperimentConfig,
    condition: Condition,
    seeds: &'a [u64],
    methods: &'a Methods,
    device: &'a Device,
}

impl Evaluation<'_> {
    /// The first policy the methods name (base, refined, the gaze head's), whose metadata
    /// gives the tokenizer and normalization.
    ///
    /// # Errors
    /// [`EvalError::Run`] when the run lacks a checkpoint the methods read, or they name none.
    fn first_policy(&self) -> Result<&str> {
        let methods = self.methods;
        let have = |n: &str| self.run.checkpoint_meta(n).is_file();
        if let Some(missing) = methods.checkpoints().iter().find(|n| !have(n)) {
            return Err(EvalError::Run {
                path: self.run.root().to_path_buf(),
                reason: format!("holds no `{missing}` checkpoint: train first"),
            });
        }
        methods
            .base
            .as_deref()
            .or(methods.refined.as_deref())
            .or(methods.gaze.as_ref().map(|(_, p)| p.as_str()))
            .ok_or_else(|| EvalError::Run {
                path: self.run.root().to_path_buf(),
                reason: "nothing to evaluate: no base, gaze or refined checkpoint named".into(),
            })
    }

    /// The maps of `frames` by their `report.json` names: the base's attention, the gaze
    /// head's map and the refined policy's attention, each one the methods name.
    fn maps(&self, reader: &Reader<'_>, frames: &[SgtFrame]) -> Result<NamedMaps> {
        let (run, device, seed) = (&self.run, self.device, self.cfg.seed);
        let load = |name: &str| {
            load_checkpoint(&run.checkpoint(name), &run.checkpoint_meta(name), device)
                .map(|(n, _)| n.with_kernels(self.cfg.kernels))
        };
        let mut maps = Vec::new();
        if let Some(base) = &self.methods.base {
            maps.push((
                "base_attention",
                attention_maps(&load(base)?, reader, frames, seed)?,
            ));
        }
        if let Some((head_name, reads)) = &self.methods.gaze {
            let (head, _) = load_gaze_head(
                &run.checkpoint(head_name),
                &run.checkpoint_meta(head_name),
                device,
            )?;
            maps.push((
                "gaze_head",
                gaze_maps(&head, &load(reads)?, reader, frames)?,
            ));
        }
        if let Some(refined) = &self.methods.refined {
            maps.push((
                "refined_attention",
                attention_maps(&load(refined)?, reader, frames, seed)?,
            ));
        }
        Ok(maps)
    }

    /// The closed-loop outcomes on the paired seeds, by label: the base's (unless the methods
    /// skip them) and the refined policy's.
    fn episodes(&self) -> Result<BTreeMap<String, Vec<EpisodeOutcome>>> {
        let (run, cfg) = (&self.run, &self.cfg);
        let mut episodes = BTreeMap::new();
        let mut run_policy = |name: &str, label: &str| -> Result<()> {
            let mut policy = Policy::load(
                &run.checkpoint(name),
                &run.checkpoint_meta(name),
                self.device,
                cfg.seed,
            )?
            .with_kernels(cfg.kernels);
            if let Some(n) = self.methods.execute_steps {
                policy.set_execute_steps(n)?;
            }
            let outcomes = evaluate(
                &mut policy,
                cfg.task,
                self.condition,
                self.seeds,
                &cfg.sim,
                cfg.eval.parallel_envs,
            )?;
            episodes.insert(label.to_string(), outcomes);
            Ok(())
        };
        if let Some(base) = self
            .methods
            .base
            .as_deref()
            .filter(|_| !self.methods.skip_base_episodes)
        {
            run_policy(base, BASE)?;
        }
        if let Some(refined) = &self.methods.refined {
            run_policy(refined, ACTGAZE)?;
        }
        Ok(episodes)
    }

    /// The report of `records`: their numbers and failures, the steps of the standard stages
    /// and of every checkpoint evaluated, the checkpoints behind the methods, and the wall time
    /// since `started`.
    fn report(&self, records: &Records, started: Instant, backend: &str) -> Report {
        let (run, cfg, methods) = (&self.run, &self.cfg, self.methods);
        let (s_gt, success, p_values) = recompute_from_records(records);
        let capture = CaptureRange::of_episodes(cfg.task, self.condition, self.seeds, &cfg.sim);
        let failures = Failures::of(&records.episodes, capture);
        // Steps of the standard stages and of every checkpoint the report evaluates.
        let mut names: Vec<&str> = vec!["stage1", "gaze", "base", "stage3"];
        names.extend(methods.checkpoints());
        let steps = names
            .iter()
            .filter_map(|n| {
                steps_of(run, n).map(|s| (if *n == "gaze" { "stage2" } else { *n }.to_string(), s))
            })
            .collect();
        let used = Checkpoints {
            base: methods.base.clone(),
            gaze_head: methods.gaze.as_ref().map(|(h, p)| format!("{h} on {p}")),
            actgaze: methods.refined.clone(),
        };
        Report {
            schema: REPORT_SCHEMA,
            task: cfg.task.to_string(),
            condition: self.condition,
            episodes: self.seeds.len(),
            seeds: self.seeds.to_vec(),
            s_gt,
            success,
            p_values,
            steps,
            checkpoints: used,
            failures,
            method: methods.method,
            stage1_convergence: stage1_convergence(run, cfg),
            execute_steps: methods.execute_steps,
            teacher: records.teacher.clone(),
            pretrain_targets: Some(pretrain_targets(cfg).to_string()),
            wall_s: started.elapsed().as_secs_f64(),
            backend: backend.to_string(),
        }
    }
}

/// The heatmap sheets in `dir` of the first frame of each phase: the frame under each of
/// `maps`.
fn write_heatmaps(
    dir: &Path,
    task: TaskName,
    frames: &[SgtFrame],
    maps: &[(&str, Vec<Vec<f32>>)],
) -> Result<()> {
    let mut seen = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        if seen.contains(&f.phase) {
            continue;
        }
        seen.push(f.phase);
        let rows: Vec<(&str, &[f32])> = maps.iter().map(|(n, m)| (*n, m[i].as_slice())).collect();
        let labels: Vec<&str> = maps.iter().map(|(n, _)| map_label(n)).collect();
        let name = format!("{}-seed{}-t{:03}", f.phase.as_str(), f.seed, f.t);
        let title = format!(
            "{}, held-out expert frame: phase {}, seed {}, step {}",
            task,
            f.phase.as_str(),
            f.seed,
            f.t
        );
        write_sheet(
            dir,
            &name,
            &f.images,
            &f.mask,
            &rows,
            &labels,
            &actgaze_sim::CAMERA_NAMES,
            &title,
        )?;
    }
    Ok(())
}

/// The files of the report `stem` in a directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReportPaths {
    /// `<stem>.json`: the [`Report`].
    pub json: PathBuf,
    /// `<stem>.md`: [`to_markdown`].
    pub markdown: PathBuf,
    /// `<stem>-records.json`: the [`Records`].
    pub records: PathBuf,
    /// `<stem>-contact.svg`: [`contact_svg`] of the records.
    pub contact: PathBuf,
}

impl ReportPaths {
    /// The files of the report `stem` in `dir`.
    pub fn new(dir: &Path, stem: &str) -> ReportPaths {
        ReportPaths {
            json: dir.join(format!("{stem}.json")),
            markdown: dir.join(format!("{stem}.md")),
            records: dir.join(format!("{stem}-records.json")),
            contact: dir.join(format!("{stem}-contact.svg")),
        }
    }

    fn any_exists(&self) -> bool {
        [&self.json, &self.markdown, &self.records, &self.contact]
            .iter()
            .any(|p| p.exists())
    }
}

/// What [`contact_svg`] draws for the records: per method, the closest lateral errors of the
/// episodes that touched the target and the number that never did.
pub fn contact_rows(records: &Records) -> Vec<ContactRow> {
    records
        .episodes
        .iter()
        .map(|(method, outcomes)| ContactRow {
            method: method.clone(),
            lateral_mm: lateral_errors_mm(outcomes),
            never_touched: outcomes
                .iter()
                .filter(|o| o.diagnostics.closest_contact.is_none())
                .count(),
        })
        .collect()
}

/// Writes the report files of `stem` into `dir`, each atomically: records, `report.json`,
/// Markdown and the contact plot (from `records` and `report.failures.capture`). Call it with a
/// stem from [`free_stem`] so that no earlier report is overwritten.
///
/// # Errors
/// [`actgaze_core::CoreError`] when a file cannot be written; [`crate::EvalError::Plot`] when
/// the contact plot cannot be drawn.
pub fn write_report(
    dir: &Path,
    stem: &str,
    report: &Report,
    records: &Records,
) -> Result<ReportPaths> {
    let paths = ReportPaths::new(dir, stem);
    write_json(&paths.records, records)?;
    write_json(&paths.json, report)?;
    actgaze_core::run::atomic_write(&paths.markdown, to_markdown(report).as_bytes())?;
    let svg = contact_svg(
        &report.task,
        report.condition,
        report.failures.capture.as_ref(),
        &contact_rows(records),
    )?;
    actgaze_core::run::atomic_write(&paths.contact, svg.as_bytes())?;
    Ok(paths)
}

/// Takes the first free report stem `report`, `report-2`, ... in `dir`: one for which neither
/// any of the [`ReportPaths`] nor `<stem>-heatmaps/` exists (reports are never overwritten).
/// It reserves the stem by creating `<stem>-heatmaps/` (`create_dir` fails on a directory that
/// exists, atomically), so two evaluations of one run started together take different stems
/// instead of both writing the first free one.
///
/// # Errors
/// [`EvalError::Core`] naming the directory when it cannot be created for another reason
/// than that it exists.
pub fn free_stem(dir: &Path, stem: &str) -> Result<String> {
    let mut name = stem.to_string();
    let mut k = 2;
    loop {
        if !ReportPaths::new(dir, &name).any_exists() {
            let heatmaps = dir.join(format!("{name}-heatmaps"));
            match std::fs::create_dir(&heatmaps) {
                Ok(()) => return Ok(name),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {}
                Err(e) => {
                    let e = actgaze_core::io::IoError::new("create directory", heatmaps, e);
                    return Err(EvalError::Core(e.into()));
                }
            }
        }
        name = format!("{stem}-{k}");
        k += 1;
    }
}

/// Removes what an evaluation killed part way left in `dir` under the stem `stem` or
/// `stem-N`: a reserved `<name>-heatmaps/` with no `<name>.json` (the report proper, written
/// after the records and the heatmaps), together with that stem's records, Markdown and
/// contact plot if any. Returns the stems removed, so that [`free_stem`] gives the next report
/// the first of them again. Call it only while holding the directory's lock
/// ([`actgaze_core::lock::DirLock`]): then no live evaluation can be writing them.
///
/// # Errors
/// [`EvalError::Core`] naming the directory or file that cannot be listed or removed.
pub fn clear_unfinished(dir: &Path, stem: &str) -> Result<Vec<String>> {
    use actgaze_core::io::IoContext as _;
    let core = |e: actgaze_core::io::IoError| EvalError::Core(e.into());
    let mut removed = Vec::new();
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(removed),
        Err(e) => return Err(core(actgaze_core::io::IoError::new("list", dir, e))),
    };
    for entry in entries {
        let entry = entry.io("list", dir).map_err(core)?;
        let file_name = entry.file_name().to_string_lossy().into_owned();
        let Some(name) = file_name.strip_suffix("-heatmaps") else {
            continue;
        };
        let numbered = name
            .strip_prefix(stem)
            .and_then(|rest| rest.strip_prefix('-'))
            .is_some_and(|k| !k.is_empty() && k.bytes().all(|b| b.is_ascii_digit()));
        if (name != stem && !numbered) || !entry.path().is_dir() {
            continue;
        }
        let paths = ReportPaths::new(dir, name);
        if paths.json.exists() {
            continue;
        }
        for file in [&paths.records, &paths.markdown, &paths.contact] {
            match std::fs::remove_file(file) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(core(actgaze_core::io::IoError::new("remove", file, e)));
                }
                _ => {}
            }
        }
        let heatmaps = entry.path();
        std::fs::remove_dir_all(&heatmaps)
            .io("remove", &heatmaps)
            .map_err(core)?;
        removed.push(name.to_string());
    }
    removed.sort();
    Ok(removed)
}

/// Gives back a stem that [`free_stem`] reserved and nothing was written under: removes
/// `<stem>-heatmaps/` in `dir` when it is empty, and leaves it (and everything else) alone
/// otherwise.
pub fn release_stem(dir: &Path, stem: &str) {
    // `remove_dir` refuses a directory that holds anything, so written heatmaps stay.
    let _ = std::fs::remove_dir(dir.join(format!("{stem}-heatmaps")));
}

/// The report as Markdown: the S_GT table (with chance), the success table, and the failure
/// table of the condition with each method's closest contacts and furthest phases
/// ([`Failures::to_markdown`]).
pub fn to_markdown(r: &Report) -> String {
    let mut s = format!("# ActGaze report: {} ({})\n\n", r.task, r.condition);
    s.push_str(&sgt_markdown(r));
    if let Some(t) = &r.teacher {
        s.push_str(&teacher_markdown(t));
    }
    if let Some(p) = &r.pretrain_targets {
        s.push_str(&format!("\nPerception pretraining targets: `{p}`.\n"));
    }
    s.push_str(&success_markdown(r));
    let mut failures = r.failures.clone();
    if r.method.grounding().is_some()
        && let Some(m) = failures.methods.remove(ACTGAZE)
    {
        failures.methods.insert(r.method.as_str().into(), m);
    }
    s.push_str(&failures.to_markdown(r.condition));
    s.push_str(&steps_markdown(r));
    s.push_str(&convergence_markdown(r.stage1_convergence.as_ref()));
    s.push_str(&checkpoints_markdown(&r.checkpoints));
    s
}

/// `report.md`'s S_GT table: each map the report has, the teacher's two, and chance.
fn sgt_markdown(r: &Report) -> String {
    let mut maps = Table::new(["map", "S_GT"]);
    for (key, v) in r.s_gt.maps() {
        if let Some(v) = v {
            maps.row([key.to_string(), format!("{v:.4}")]);
        }
    }
    for (key, v) in [
        ("teacher, dense (ceiling)", r.s_gt.teacher_dense),
        (
            "teacher, Stage II's sampled targets",
            r.s_gt.teacher_sampled,
        ),
    ] {
        if let Some(v) = v {
            maps.row([key.to_string(), format!("{v:.4}")]);
        }
    }
    maps.row(["chance".to_string(), format!("{:.4}", r.s_gt.chance)]);
    format!(
        "S_GT over {} held-out expert frames rendered under `{}` (higher is better):\n\n{maps}",
        r.s_gt.frames, r.condition
    )
}

/// The paragraph on the run's teacher's ceiling (`teacher.json`).
fn teacher_markdown(t: &TeacherCeiling) -> String {
    let estimators: Vec<String> = t
        .dense_by_estimator
        .iter()
        .map(|(k, v)| format!("{k} {v:.4}"))
        .collect();
    format!(
        "\nThe teacher (`teacher.json`) on {} of these frames, chance {:.4} there: dense \
         {:.4} (within views alone {:.4}, camera weights alone {:.4}; by estimator: {}), \
         Stage II's sampled targets {:.4} (K = {} of {} blocks per view, M = {}); the \
         sampled blocks hold a relevant one in {:.1} % of the views that have one; \
         split-half correlation of the block responses {:.3} (`{}`).\n",
        t.frames,
        t.chance,
        t.dense,
        t.dense_within_view,
        t.dense_camera,
        estimators.join(", "),
        t.sampled,
        t.k,
        t.candidates,
        t.draws,
        100.0 * t.sampled_holds_relevant,
        t.split_half,
        t.estimator.as_str()
    )
}

/// The closed-loop success table and paired test, with the `--execute-steps` override and the
/// grounding baseline that filled the `actgaze` rows, when there are.
fn success_markdown(r: &Report) -> String {
    let mut s = format!(
        "\nClosed-loop success, {} paired episodes (seeds {}..={}):\n\n",
        r.episodes,
        r.seeds.first().copied().unwrap_or(0),
        r.seeds.last().copied().unwrap_or(0)
    );
    let grounding = r.method.grounding();
    let mut success = Table::new(["method", "success", "Wilson 95%"]);
    for (k, v) in r.success.rows() {
        // A grounding baseline's run fills the `actgaze` rows with its own policy.
        let k = match grounding {
            Some(_) if k == ACTGAZE => r.method.as_str(),
            _ => k,
        };
        success.row([
            k.to_string(),
            format!(
                "{}/{} ({:.1}%)",
                v.successes,
                v.episodes,
                100.0 * v.successes as f64 / v.episodes.max(1) as f64
            ),
            format!("[{:.1}%, {:.1}%]", 100.0 * v.ci95.0, 100.0 * v.ci95.1),
        ]);
    }
    s.push_str(&success.to_string());
    if let Some(v) = r.p_values.actgaze_vs_base {
        let name = if grounding.is_some() {
            r.method.as_str()
        } else {
            ACTGAZE
        };
        s.push_str(&format!("\n{name}_vs_base: exact McNemar p = {v:.4}\n"));
    }
    if let Some(n) = r.execute_steps {
        s.push_str(&format!(
            "\nReplanning: {n} actions of each chunk executed (`--execute-steps`, not the \
             checkpoints' `policy.execute_steps`).\n"
        ));
    }
    if let Some(kind) = grounding {
        s.push_str(&format!(
            "\nMethod: {} (its policy fills the `actgaze` fields and `refined_attention` of \
             report.json).\n",
            kind.title()
        ));
    }
    s
}

/// The line of steps per stage, backend and evaluation time.
fn steps_markdown(r: &Report) -> String {
    let steps: Vec<String> = r.steps.iter().map(|(k, v)| format!("{k} {v}")).collect();
    format!(
        "\nSteps: {}; backend {}; evaluation {:.0} s\n",
        steps.join(", "),
        r.backend,
        r.wall_s
    )
}

/// Stage I's convergence line, each warning after it in bold, or that none was recorded.
fn convergence_markdown(c: Option<&Convergence>) -> String {
    let Some(c) = c else {
        return "\nStage I convergence: not recorded (the run holds no `stage1` checkpoint, or \
                the report predates the field).\n"
            .into();
    };
    let line = c.line();
    let mut lines = line.lines();
    let mut s = String::new();
    if let Some(first) = lines.next() {
        s.push_str(&format!("\n{first}\n"));
    }
    for warning in lines {
        s.push_str(&format!("\n**{warning}**\n"));
    }
    s
}

/// The line of checkpoints behind the methods, nothing when the report names none.
fn checkpoints_markdown(c: &Checkpoints) -> String {
    if c.is_empty() {
        return String::new();
    }
    let named: Vec<String> = [
        (ACTGAZE, &c.actgaze),
        (BASE, &c.base),
        ("gaze_head", &c.gaze_head),
    ]
    .iter()
    .filter_map(|(k, v)| Some(format!("{k} = {}", v.as_ref()?)))
    .collect();
    format!("\nCheckpoints: {}\n", named.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;
    use actgaze_sim::Phase;

    #[test]
    fn an_unfinished_report_is_cleared_and_its_stem_taken_again() {
        let dir = std::env::temp_dir().join(format!("actgaze-unfinished-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        // A finished report, a killed one (heatmaps and records, no report.json), another
        // report kind and a stranger's directory.
        assert_eq!(free_stem(&dir, "report").expect("stem"), "report");
        std::fs::write(dir.join("report.json"), "{}").expect("json");
        assert_eq!(free_stem(&dir, "report").expect("stem"), "report-2");
        std::fs::write(dir.join("report-2-heatmaps/sheet.png"), b"png").expect("sheet");
        std::fs::write(dir.join("report-2-records.json"), "{").expect("records");
        std::fs::create_dir(dir.join("report-dataset-heatmaps")).expect("other kind");
        std::fs::create_dir(dir.join("report-x-heatmaps")).expect("stranger");

        assert_eq!(
            clear_unfinished(&dir, "report").expect("cleared"),
            ["report-2"]
        );
        assert!(!dir.join("report-2-heatmaps").exists());
        assert!(!dir.join("report-2-records.json").exists());
        for kept in [
            "report.json",
            "report-heatmaps",
            "report-dataset-heatmaps",
            "report-x-heatmaps",
        ] {
            assert!(dir.join(kept).exists(), "{kept}");
        }
        assert_eq!(free_stem(&dir, "report").expect("stem"), "report-2");
        assert!(
            clear_unfinished(&dir.join("missing"), "report")
                .expect("none")
                .is_empty()
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn numbers_are_recomputed_from_the_records() {
        let o = |seed, success| EpisodeOutcome {
            seed,
            success,
            failure: None,
            steps: 10,
            diagnostics: actgaze_sim::EpisodeDiagnostics {
                outcome: if success {
                    actgaze_sim::Outcome::Success
                } else {
                    actgaze_sim::Outcome::MissedGrasp
                },
                furthest_phase: Phase::Grasp,
                closest_contact: None,
                touches: 0,
                missed_closes: 1,
                steps: 10,
            },
        };
        let records = Records {
            episodes: [
                (
                    "base".to_string(),
                    vec![o(1, true), o(2, false), o(3, false)],
                ),
                (
                    "actgaze".to_string(),
                    vec![o(1, true), o(2, true), o(3, true)],
                ),
            ]
            .into_iter()
            .collect(),
            frames: vec![SgtRecord {
                seed: 9,
                t: 0,
                phase: Phase::Align,
                relevant_patches: 192,
                patches: 768,
                alignment: [("gaze_head".to_string(), 0.5f32)].into_iter().collect(),
            }],
            teacher: None,
        };
        let (s_gt, success, p) = recompute_from_records(&records);
        assert_eq!(s_gt.gaze_head, Some(0.5));
        assert_eq!(s_gt.base_attention, None);
        assert_eq!(s_gt.chance, 0.25);
        assert_eq!(s_gt.frames, 1);
        assert_eq!(success.actgaze.as_ref().map(|s| s.successes), Some(3));
        assert_eq!(success.base.as_ref().map(|s| s.successes), Some(1));
        assert!((p.actgaze_vs_base.expect("paired") - 0.5).abs() < 1e-12);
    }
}
