//! Run directories are owned, as `cargo xtask train` and `eval` meet them: a directory another
//! job holds is refused at once naming its lock, two trains started together leave one run, a
//! finished run is refused unless `--resume` or `--overwrite`, and a killed job's stale lock and
//! temporary files are reported and cleared.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};

use actgaze_core::ExperimentConfig;
use actgaze_core::lock::LOCK_FILE;

mod common;

/// A process id that runs nowhere: above the kernel's maximum (`pid_max` is at most 2^22).
const DEAD: u32 = 4_000_000_000;

/// A fresh scratch directory with the smoke preset's config (its data under it) in `smoke.toml`.
fn scratch(name: &str) -> (PathBuf, PathBuf) {
    let dir = common::scratch(&format!("rundir-{name}"));
    let config = common::smoke_config(&dir);
    (dir, config)
}

fn xtask(args: &[&str], config: &Path, out: &Path) -> Command {
    let mut cmd = common::xtask();
    cmd.args(args)
        .args(["--backend", "cpu", "--config"])
        .arg(config)
        .arg("--out")
        .arg(out);
    cmd
}

fn train(extra: &[&str], config: &Path, out: &Path) -> (Output, String) {
    let mut args = vec!["train", "--stages", "1"];
    args.extend_from_slice(extra);
    common::output(&mut xtask(&args, config, out))
}

/// Every file name in `dir`, sorted.
fn names(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .expect("list")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

fn lock_owner(dir: &Path) -> Option<u32> {
    std::fs::read_to_string(dir.join(LOCK_FILE))
        .ok()?
        .trim()
        .parse()
        .ok()
}

/// The steps of Stage I's metric lines in `run`, in file order.
fn stage1_steps(run: &Path) -> Vec<usize> {
    actgaze_train::metrics::read_stage(&run.join("metrics.jsonl"), "stage1")
        .expect("metrics")
        .iter()
        .map(|m| m.step)
        .collect()
}

#[test]
fn a_directory_another_job_holds_is_refused_by_train_and_eval_naming_its_lock() {
    let (dir, config) = scratch("held");
    let run = dir.join("run");
    std::fs::create_dir_all(&run).expect("run dir");
    let cfg = ExperimentConfig::load(&config).expect("config");
    std::fs::write(run.join("config.toml"), cfg.to_toml_string()).expect("run config");
    // This test's own process is alive: its lock is held, not stale.
    let me = std::process::id();
    std::fs::write(run.join(LOCK_FILE), format!("{me}\n")).expect("lock");
    let before = names(&run);

    let (output, text) = train(&[], &config, &run);
    assert!(
        !output.status.success(),
        "train into a held directory:\n{text}"
    );
    let (eval, eval_text) = {
        let output = common::xtask()
            .args(["eval", "--backend", "cpu", "--episodes", "1", "--run"])
            .arg(&run)
            .output()
            .expect("xtask runs");
        let text = String::from_utf8_lossy(&output.stderr).into_owned();
        (output, text)
    };
    assert!(
        !eval.status.success(),
        "eval of a held directory:\n{eval_text}"
    );
    for text in [&text, &eval_text] {
        assert!(text.contains(&format!("in use by process {me}")), "{text}");
        assert!(
            text.contains(&run.join(LOCK_FILE).display().to_string()),
            "{text}"
        );
    }
    assert_eq!(
        names(&run),
        before,
        "nothing written into the held directory"
    );
    assert_eq!(
        lock_owner(&run),
        Some(me),
        "the holder's lock is left alone"
    );
    assert!(
        !dir.join("data").exists(),
        "refused before any data is made"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn of_two_trains_on_one_directory_the_second_refuses_and_the_run_is_owned_after() {
    let (dir, config) = scratch("two");
    let run = dir.join("run");
    // All three stages: the first is busy long after the second has come and gone.
    let mut first: Child = xtask(&["train", "--stages", "1,2,3"], &config, &run)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("first train starts");
    // The first holds the directory once its lock names it.
    while lock_owner(&run) != Some(first.id()) {
        assert!(
            first.try_wait().expect("first train").is_none(),
            "the first train ended before it held {}",
            run.display()
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let (second, text) = train(&[], &config, &run);
    // Still the first's lock after the second ended: the second ran while the first held it.
    assert_eq!(
        lock_owner(&run),
        Some(first.id()),
        "the first train finished before the second could be checked"
    );
    assert!(!second.status.success(), "the second train:\n{text}");
    assert!(
        text.contains(&format!("in use by process {}", first.id())),
        "{text}"
    );
    let first = first.wait_with_output().expect("first train");
    assert!(
        first.status.success(),
        "the first train:\n{}",
        String::from_utf8_lossy(&first.stderr)
    );
    assert!(!run.join(LOCK_FILE).exists(), "the lock is released");
    let steps = stage1_steps(&run);
    assert!(!steps.is_empty());
    assert!(
        steps.windows(2).all(|w| w[0] < w[1]),
        "one run's metric lines, not two interleaved: {steps:?}"
    );
    let weights = std::fs::read(run.join("stage1.safetensors")).expect("stage1");

    // A finished run is refused, naming the directory and the two ways on.
    let (again, text) = train(&[], &config, &run);
    assert!(
        !again.status.success(),
        "train over a finished run:\n{text}"
    );
    for needle in [
        run.display().to_string(),
        "--resume".into(),
        "--overwrite".into(),
    ] {
        assert!(text.contains(&needle), "{needle}: {text}");
    }
    assert_eq!(
        std::fs::read(run.join("stage1.safetensors")).ok(),
        Some(weights.clone())
    );

    // A killed job's lock and temporary file: reported, taken over, cleared.
    std::fs::write(run.join(LOCK_FILE), format!("{DEAD}\n")).expect("stale lock");
    let leftover = run.join(format!(".stage1.safetensors.{DEAD}.tmp"));
    std::fs::write(&leftover, b"half a checkpoint").expect("leftover");
    let (resumed, text) = train(&["--resume"], &config, &run);
    assert!(resumed.status.success(), "--resume:\n{text}");
    assert!(
        text.contains(&format!("locked by process {DEAD}, which no longer runs")),
        "{text}"
    );
    assert!(text.contains("cleared 1 temporary file"), "{text}");
    assert!(!leftover.exists() && !run.join(LOCK_FILE).exists());
    assert_eq!(
        std::fs::read(run.join("stage1.safetensors")).ok(),
        Some(weights),
        "--resume keeps the saved stage"
    );
    assert_eq!(stage1_steps(&run), steps);

    // --overwrite removes the old run first: its metric lines are not appended to.
    let (overwritten, text) = train(&["--overwrite"], &config, &run);
    assert!(overwritten.status.success(), "--overwrite:\n{text}");
    assert!(text.contains("overwrite: removed"), "{text}");
    assert_eq!(stage1_steps(&run), steps, "the new run's lines only");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_evaluation_killed_part_way_leaves_nothing_the_next_one_trips_on() {
    let (dir, config) = scratch("killed-eval");
    let run = dir.join("run");
    let output = xtask(&["train", "--stages", "1,2,3"], &config, &run)
        .output()
        .expect("xtask runs");
    assert!(
        output.status.success(),
        "train:\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let eval = |episodes: &str| {
        let mut cmd = common::xtask();
        cmd.args(["eval", "--backend", "cpu", "--episodes", episodes, "--run"])
            .arg(&run);
        cmd
    };
    // The heatmaps are drawn before the closed-loop episodes: kill -9 once the first sheet
    // is on disk, in the middle of the evaluation.
    let mut child = eval("40")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("eval starts");
    let sheets = run.join("report-heatmaps");
    while !sheets.read_dir().is_ok_and(|mut d| d.next().is_some()) {
        assert!(
            child.try_wait().expect("eval").is_none(),
            "the evaluation ended before it drew a heatmap"
        );
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    child.kill().expect("kill -9");
    child.wait().expect("reaped");
    assert!(
        !run.join("report.json").exists(),
        "the evaluation finished before it was killed; nothing was tested"
    );
    assert_eq!(lock_owner(&run), Some(child.id()), "the killed job's lock");

    let output = eval("2").output().expect("eval runs");
    let text = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(output.status.success(), "eval after the kill:\n{text}");
    assert!(
        text.contains(&format!(
            "locked by process {}, which no longer runs",
            child.id()
        )),
        "{text}"
    );
    assert!(
        text.contains("removed the unfinished report report"),
        "{text}"
    );
    // The killed evaluation's stem is taken again, whole, and nothing else is left.
    assert!(run.join("report.json").is_file() && run.join("report.md").is_file());
    let left: Vec<String> = names(&run)
        .into_iter()
        .filter(|n| n.starts_with("report-2") || n.ends_with(".tmp") || n == LOCK_FILE)
        .collect();
    assert!(left.is_empty(), "{left:?}");
    std::fs::remove_dir_all(&dir).ok();
}
