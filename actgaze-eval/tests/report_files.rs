//! The report files from hand-made records: the failure table of `report.md`, the typed
//! `failures` of `report.json`, and `report-contact.svg`, written beside earlier reports under a
//! free stem.

use std::collections::BTreeMap;
use std::path::PathBuf;

use actgaze_core::config::SimConfig;
use actgaze_core::{Condition, TaskName};
use actgaze_eval::failures::{CaptureRange, Failures};
use actgaze_eval::report::{
    REPORT_SCHEMA, Records, Report, ReportPaths, free_stem, recompute_from_records, write_report,
};
use actgaze_sim::{ContactError, EpisodeDiagnostics, EpisodeOutcome, Outcome, Phase};

/// A fresh directory under the system temp dir, removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> TempDir {
        let dir = std::env::temp_dir().join(format!(
            "actgaze-report-{name}-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("create temp dir");
        TempDir(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

const SEED0: u64 = 1_000_000;

/// Episodes with `counts[k]` episodes of `Outcome::ALL[k]`, in seed order. Successes, jams and
/// timeouts while aligning touched the target (lateral errors 0.4, 0.8, ... mm); the others never
/// did.
fn episodes(counts: [usize; 7]) -> Vec<EpisodeOutcome> {
    let mut v = Vec::new();
    for (k, &o) in Outcome::ALL.iter().enumerate() {
        for _ in 0..counts[k] {
            let touched = matches!(
                o,
                Outcome::Success | Outcome::Jam | Outcome::TimeoutAligning
            );
            let lateral = 0.4 * (v.len() % 9 + 1) as f32;
            v.push(EpisodeOutcome {
                seed: SEED0 + v.len() as u64,
                success: o == Outcome::Success,
                failure: None,
                steps: 100,
                diagnostics: EpisodeDiagnostics {
                    outcome: o,
                    furthest_phase: if touched { Phase::Align } else { Phase::Grasp },
                    closest_contact: touched.then_some(ContactError {
                        lateral_mm: lateral,
                        yaw_deg: 0.0,
                    }),
                    touches: usize::from(touched),
                    missed_closes: 0,
                    steps: 100,
                },
            });
        }
    }
    v
}

const BASE: [usize; 7] = [1, 2, 3, 4, 5, 6, 7];
const ACTGAZE: [usize; 7] = [9, 1, 0, 2, 8, 3, 5];

fn report_and_records() -> (Report, Records) {
    let records = Records {
        episodes: [
            ("base".to_string(), episodes(BASE)),
            ("actgaze".to_string(), episodes(ACTGAZE)),
        ]
        .into_iter()
        .collect(),
        frames: Vec::new(),
        teacher: None,
    };
    let seeds: Vec<u64> = (0..28).map(|i| SEED0 + i).collect();
    let (s_gt, success, p_values) = recompute_from_records(&records);
    let capture = CaptureRange::of_episodes(
        TaskName::Straw,
        Condition::Clean,
        &seeds,
        &SimConfig::default(),
    );
    let report = Report {
        schema: REPORT_SCHEMA,
        task: "straw".into(),
        condition: Condition::Clean,
        episodes: seeds.len(),
        seeds,
        s_gt,
        success,
        p_values,
        steps: BTreeMap::new(),
        checkpoints: Default::default(),
        failures: Failures::of(&records.episodes, capture),
        method: Default::default(),
        stage1_convergence: None,
        execute_steps: None,
        teacher: None,
        pretrain_targets: Some("objects".into()),
        wall_s: 0.0,
        backend: "test".into(),
    };
    (report, records)
}

/// Checks the failure table of `md` against the expected counts per method: the header names
/// every outcome by `describe()` in `Outcome::ALL` order and the total, each row's counts are the
/// expected ones and sum to its total, which is the episode count.
fn check_table(md: &str, expected: &[(&str, [usize; 7])]) -> Result<(), String> {
    let cells = |line: &str| -> Vec<String> {
        line.trim()
            .trim_matches('|')
            .split('|')
            .map(|c| c.trim().to_string())
            .collect()
    };
    let mut lines = md
        .lines()
        .skip_while(|l| !l.starts_with("How the episodes ended"))
        .skip_while(|l| !l.starts_with("| method |"));
    let header = cells(lines.next().ok_or("no failure table")?);
    let mut want = vec!["method".to_string()];
    want.extend(Outcome::ALL.iter().map(|o| o.describe().to_string()));
    want.push("total".into());
    if header != want {
        return Err(format!("header {header:?}, want {want:?}"));
    }
    lines.next().ok_or("no separator")?;
    let rows: Vec<Vec<String>> = lines
        .take_while(|l| l.starts_with('|'))
        .map(cells)
        .collect();
    if rows.len() != expected.len() {
        return Err(format!("{} rows, want {}", rows.len(), expected.len()));
    }
    for (method, counts) in expected {
        let row = rows
            .iter()
            .find(|r| r[0] == *method)
            .ok_or(format!("no row {method}"))?;
        if row.len() != want.len() {
            return Err(format!(
                "{method}: {} cells, want {}",
                row.len(),
                want.len()
            ));
        }
        let numbers: Vec<usize> = row[1..]
            .iter()
            .map(|c| c.parse().map_err(|e| format!("{method}: {c:?}: {e}")))
            .collect::<Result<_, _>>()?;
        let (outcomes, total) = numbers.split_at(Outcome::ALL.len());
        if outcomes != counts {
            return Err(format!("{method}: {outcomes:?}, want {counts:?}"));
        }
        let episodes: usize = counts.iter().sum();
        if outcomes.iter().sum::<usize>() != total[0] || total[0] != episodes {
            return Err(format!(
                "{method}: row sums to {outcomes:?} vs total {total:?}"
            ));
        }
    }
    Ok(())
}

#[test]
fn the_failure_table_counts_every_episode_once() {
    let (report, records) = report_and_records();
    let dir = TempDir::new("table");
    let paths = write_report(&dir.0, "report", &report, &records).expect("write");
    assert_eq!(paths, ReportPaths::new(&dir.0, "report"));
    let md = std::fs::read_to_string(&paths.markdown).expect("read md");
    let expected = [("actgaze", ACTGAZE), ("base", BASE)];
    check_table(&md, &expected).unwrap_or_else(|e| panic!("{e}\n{md}"));
    assert!(md.contains("How the episodes ended (clean)"), "{md}");

    // Dropping one outcome column (`dropped`, the fifth cell) from the failure table's header,
    // separator and rows fails the check.
    let (head, section) = md.split_at(md.find("How the episodes ended").expect("section"));
    let dropped: String = section
        .lines()
        .map(|l| {
            let mut cells: Vec<&str> = l.split('|').collect();
            if l.starts_with('|') {
                cells.remove(5);
            }
            cells.join("|")
        })
        .collect::<Vec<_>>()
        .join("\n");
    let dropped = format!("{head}{dropped}");
    assert!(!dropped[head.len()..].contains(Outcome::Dropped.describe()));
    assert!(check_table(&dropped, &expected).is_err());

    // One line per method: touched, median, p90, capture range, furthest phases.
    let capture = report.failures.capture.expect("capture range");
    assert!(
        md.contains(&format!("capture range {:.2} mm", capture.lateral_mm)),
        "{md}"
    );
    // base touches on successes (1), jams (5) and alignment timeouts (7): 13 of 28.
    let base_line = md
        .lines()
        .find(|l| l.starts_with("- base: "))
        .expect("base line");
    assert!(
        base_line.starts_with("- base: touched 13/28, median "),
        "{base_line}"
    );
    assert!(
        base_line.contains("p90 ") && base_line.contains(" mm"),
        "{base_line}"
    );
    assert!(
        base_line.contains(
            "furthest phase approach 0, grasp 15, lift 0, transport 0, align 13, insert 0"
        ),
        "{base_line}"
    );
    assert!(
        md.lines()
            .any(|l| l.starts_with("- actgaze: touched 22/28")),
        "{md}"
    );
}

#[test]
fn report_json_carries_the_counts_as_named_fields() {
    let (report, records) = report_and_records();
    let dir = TempDir::new("json");
    let paths = write_report(&dir.0, "report", &report, &records).expect("write");
    let back: Report = actgaze_core::run::read_json(&paths.json).expect("read report");
    assert_eq!(back, report);
    let base = &back.failures.methods["base"];
    for (k, &o) in Outcome::ALL.iter().enumerate() {
        assert_eq!(base.outcomes.get(o), BASE[k], "{o}");
    }
    assert_eq!(
        (base.episodes, base.outcomes.total(), base.touched),
        (28, 28, 13)
    );
    let raw: serde_json::Value = actgaze_core::run::read_json(&paths.json).expect("read json");
    assert_eq!(raw["failures"]["methods"]["actgaze"]["outcomes"]["jam"], 8);
    assert_eq!(
        raw["failures"]["methods"]["base"]["furthest_phase"]["grasp"],
        15
    );
    // Reports written before the failures existed still load.
    let mut old = raw.clone();
    old.as_object_mut().expect("object").remove("failures");
    let old: Report = serde_json::from_value(old).expect("old report");
    assert_eq!(old.failures, Failures::default());
    assert!(!actgaze_eval::report::to_markdown(&old).contains("How the episodes ended"));
    // Reports written before the typed S_GT table (the frame count as a float, no checkpoints)
    // still load; a fractional count is refused.
    let mut older = raw.clone();
    older["s_gt"]["frames"] = serde_json::json!(back.s_gt.frames as f64);
    older.as_object_mut().expect("object").remove("checkpoints");
    let older: Report = serde_json::from_value(older).expect("older report");
    assert_eq!(older.s_gt, back.s_gt);
    let mut bad = raw.clone();
    bad["s_gt"]["frames"] = serde_json::json!(2.5);
    assert!(serde_json::from_value::<Report>(bad).is_err());
}

#[test]
fn an_execute_steps_override_is_recorded_and_printed_and_absent_otherwise() {
    let (mut report, records) = report_and_records();
    let dir = TempDir::new("replan");
    let paths = write_report(&dir.0, "report", &report, &records).expect("write");
    let raw: serde_json::Value = actgaze_core::run::read_json(&paths.json).expect("read json");
    assert!(raw.get("execute_steps").is_none(), "no override, no field");
    assert!(!actgaze_eval::report::to_markdown(&report).contains("Replanning"));
    report.execute_steps = Some(4);
    let paths = write_report(&dir.0, "report-replan", &report, &records).expect("write");
    let back: Report = actgaze_core::run::read_json(&paths.json).expect("read report");
    assert_eq!(back.execute_steps, Some(4));
    assert!(
        actgaze_eval::report::to_markdown(&back)
            .contains("Replanning: 4 actions of each chunk executed")
    );
}

#[test]
fn the_contact_plot_has_one_mark_per_touching_episode_and_never_overwrites() {
    let (report, records) = report_and_records();
    let dir = TempDir::new("svg");
    let first = write_report(&dir.0, "report", &report, &records).expect("write");
    assert_eq!(first.contact, dir.0.join("report-contact.svg"));
    let svg = std::fs::read_to_string(&first.contact).expect("read svg");
    assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
    assert_eq!(svg.matches("<svg").count(), 1);
    assert!(svg.contains("straw (clean): closest lateral error at contact"));
    // One dot per touching episode and one legend mark per method.
    assert_eq!(svg.matches("<circle").count(), 13 + 22 + 2);
    let capture = report.failures.capture.as_ref().expect("capture range");
    let label = format!("capture range {:.2} mm", capture.lateral_mm);
    assert!(svg.contains(&label), "{svg}");
    assert!(svg.contains("base: 13 touched") && svg.contains("15 never touched"));
    assert!(svg.contains("actgaze: 22 touched") && svg.contains("6 never touched"));

    // A second evaluation goes to `report-2.*`, contact plot included; the first stays.
    let stem = free_stem(&dir.0, "report").expect("reserve a stem");
    assert_eq!(stem, "report-2");
    let mut second = report.clone();
    second.failures.methods.remove("actgaze");
    let mut fewer = records.clone();
    fewer.episodes.remove("actgaze");
    let paths = write_report(&dir.0, &stem, &second, &fewer).expect("write again");
    assert_eq!(paths.contact, dir.0.join("report-2-contact.svg"));
    let svg2 = std::fs::read_to_string(&paths.contact).expect("read svg");
    assert_eq!(svg2.matches("<circle").count(), 13 + 1);
    assert_eq!(std::fs::read_to_string(&first.contact).expect("first"), svg);
    // A stem is taken as soon as any of its files exists, the plot too.
    std::fs::write(dir.0.join("report-3-contact.svg"), "<svg/>").expect("write stray plot");
    assert_eq!(free_stem(&dir.0, "report").expect("reserve"), "report-4");
    // Taking a stem reserves it (its heatmaps directory): the next caller gets the one after,
    // as two evaluations of one run started together do.
    assert!(dir.0.join("report-4-heatmaps").is_dir());
    assert_eq!(free_stem(&dir.0, "report").expect("reserve"), "report-5");
}

#[test]
fn stage1_convergence_is_printed_with_its_warning_and_old_reports_load_without_it() {
    use actgaze_core::convergence::Convergence;
    let (mut report, records) = report_and_records();
    // Capped at 1000 steps far above eps_act, the loss still falling 0.1 per 1000 steps.
    let curve: Vec<(usize, f64)> = (1..=10)
        .map(|k| (100 * k, 0.5 - 0.0001 * (100 * k) as f64))
        .collect();
    let c = Convergence::from_curve(&curve, 0.002, 1000).expect("curve");
    assert!(c.not_converged);
    report.stage1_convergence = Some(c.clone());
    let dir = TempDir::new("convergence");
    let paths = write_report(&dir.0, "report", &report, &records).expect("write");
    let back: Report = actgaze_core::run::read_json(&paths.json).expect("read report");
    assert_eq!(back.stage1_convergence.as_ref(), Some(&c));
    let md = std::fs::read_to_string(&paths.markdown).expect("md");
    assert!(
        md.contains("did not reach eps_act 0.002 in 1000 steps (cap 1000)"),
        "{md}"
    );
    assert!(md.contains("-0.10000 per 1000 steps"), "{md}");
    assert!(md.contains("**WARNING: Stage I has not converged"), "{md}");
    let raw: serde_json::Value = actgaze_core::run::read_json(&paths.json).expect("read json");
    assert_eq!(raw["stage1_convergence"]["not_converged"], true);
    // A converged Stage I prints no warning.
    report.stage1_convergence = Some(Convergence::from_final(40, 0.001, 0.002, 1000));
    let md = actgaze_eval::report::to_markdown(&report);
    assert!(md.contains("reached eps_act 0.002 at step 40"), "{md}");
    assert!(!md.contains("WARNING"), "{md}");
    // Reports written before the field existed load without it.
    let mut old = raw.clone();
    old.as_object_mut()
        .expect("object")
        .remove("stage1_convergence");
    let old: Report = serde_json::from_value(old).expect("old report");
    assert_eq!(old.stage1_convergence, None);
    assert!(actgaze_eval::report::to_markdown(&old).contains("Stage I convergence: not recorded"));
}

#[test]
fn a_failed_evaluation_gives_its_reserved_stem_back() {
    let dir = TempDir::new("failed");
    let stem = free_stem(&dir.0, "report").expect("reserve a stem");
    assert!(dir.0.join("report-heatmaps").is_dir());
    // Not a run directory: no config.toml, so the evaluation fails before it writes anything.
    let seeds = [1_000_000u64];
    let err = actgaze_eval::report::evaluate_and_report(
        &dir.0,
        &stem,
        Condition::Clean,
        &seeds,
        &actgaze_eval::report::Methods::standard(&dir.0),
        &burn::tensor::Device::flex(),
        "flex",
    )
    .expect_err("not a run");
    assert!(err.to_string().contains("config.toml"), "{err}");
    assert!(
        !dir.0.join("report-heatmaps").exists(),
        "the stem is free again"
    );
    assert_eq!(free_stem(&dir.0, "report").expect("reserve"), "report");
    // A stem with written heatmaps is kept.
    std::fs::write(dir.0.join("report-heatmaps").join("a.png"), b"png").expect("write");
    actgaze_eval::report::release_stem(&dir.0, "report");
    assert!(dir.0.join("report-heatmaps").join("a.png").is_file());
}
