//! The installed `actgaze` binary: the same commands and options as `cargo xtask`, and its
//! presets usable outside a clone.

use std::process::Command;

fn actgaze(args: &[&str], dir: &std::path::Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_actgaze"))
        .args(args)
        .current_dir(dir)
        .output()
        .expect("run actgaze")
}

#[test]
fn every_user_command_has_help() {
    let here = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let top = actgaze(&["--help"], here);
    assert!(top.status.success());
    let text = String::from_utf8_lossy(&top.stdout);
    for command in [
        "train",
        "eval",
        "reproduce",
        "render",
        "demos",
        "dataset",
        "bench",
        "explain",
    ] {
        assert!(
            text.contains(command),
            "`actgaze --help` lacks {command}:\n{text}"
        );
        let help = actgaze(&[command, "--help"], here);
        assert!(help.status.success(), "actgaze {command} --help failed");
    }
    // The repository chores stay in `cargo xtask`.
    assert!(!text.contains("tidy"), "{text}");
    let train = String::from_utf8_lossy(&actgaze(&["train", "--help"], here).stdout).into_owned();
    for flag in [
        "--config",
        "--out",
        "--resume",
        "--overwrite",
        "--dataset",
        "--backend",
    ] {
        assert!(train.contains(flag), "`actgaze train --help` lacks {flag}");
    }
}

#[test]
fn outside_a_clone_the_default_preset_is_built_in() {
    // An empty directory has no configs/: `render` (cheap, the preset's [sim]) still runs on
    // the built-in quick preset and says so.
    let dir = std::env::temp_dir().join(format!("actgaze-cli-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    let out = actgaze(&["render", "--task", "straw", "--out", "views"], &dir);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("built into this binary"), "{stderr}");
    assert!(
        dir.join("views")
            .read_dir()
            .expect("views written")
            .next()
            .is_some()
    );

    // A config that is neither on disk nor a preset is an error naming the file.
    let bad = actgaze(
        &[
            "render",
            "--task",
            "straw",
            "--out",
            "v",
            "--config",
            "mine.toml",
        ],
        &dir,
    );
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("mine.toml"));
    std::fs::remove_dir_all(&dir).ok();
}
