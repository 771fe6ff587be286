//! The paper's experiments on the simulator and their combined tables: which experiments the
//! reproduction holds ([`plan()`]), where each one's run directory and report lie, the marker of a
//! finished one, and the tables shaped like the paper's (`reproduce.json` and `reproduce.md`,
//! [`combine()`], [`to_markdown()`]) built from the finished experiments' reports. `cargo xtask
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

mod combine;
mod plan;
mod render;

use std::path::{Path, PathBuf};

use actgaze_core::ExperimentConfig;
use actgaze_core::run::{atomic_write, write_json};

use crate::error::Result;

pub use combine::{
    Combined, GroundingRow, RoundRow, SgtRow, SuccessRow, VariantCell, combine,
    grounding_method_name,
};
pub use plan::{Done, Experiment, Inherit, is_done, literal_config, marker, plan};
pub use render::{ABLATION_NOTE, to_markdown};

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
    use std::collections::BTreeMap;

    use actgaze_core::{Condition, TaskName};

    use super::*;
    use crate::report::{Checkpoints, PValues, REPORT_SCHEMA, Report, SgtTable, SuccessTable};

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
