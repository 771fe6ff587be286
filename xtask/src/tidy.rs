//! `cargo xtask tidy`: repository hygiene checks that CI runs.

use std::path::Path;
use std::process::Command;

use anyhow::{Context, bail};

/// Every workspace crate's `lib.rs` (or `main.rs` for binaries) must open with a `//!` paragraph.
pub fn check_crate_docs(root: &Path) -> anyhow::Result<Vec<String>> {
    let mut problems = Vec::new();
    for entry in std::fs::read_dir(root).with_context(|| format!("read {}", root.display()))? {
        let dir = entry?.path();
        if !dir.join("Cargo.toml").is_file() || dir == root {
            continue;
        }
        let src = dir.join("src");
        let file = [src.join("lib.rs"), src.join("main.rs")]
            .into_iter()
            .find(|f| f.is_file());
        let Some(file) = file else { continue };
        let text =
            std::fs::read_to_string(&file).with_context(|| format!("read {}", file.display()))?;
        let first = text.lines().find(|l| !l.trim().is_empty()).unwrap_or("");
        if !first.starts_with("//!") {
            problems.push(format!(
                "{}: does not open with a `//!` crate doc",
                file.display()
            ));
        } else if text.lines().take_while(|l| l.starts_with("//!")).count() < 2 {
            problems.push(format!("{}: the `//!` crate doc is a single line; say what the crate owns and what it must not import", file.display()));
        }
    }
    Ok(problems)
}

/// Runs all tidy checks from the workspace root.
pub fn run(root: &Path) -> anyhow::Result<()> {
    let mut problems = check_crate_docs(root)?;
    let status = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
        .args(["fmt", "--all", "--", "--check"])
        .current_dir(root)
        .status()
        .context("run `cargo fmt --all -- --check`")?;
    if !status.success() {
        problems.push(
            "`cargo fmt --all -- --check` reports unformatted code: run `cargo fmt --all`".into(),
        );
    }
    if problems.is_empty() {
        println!("tidy: ok (crate docs present, formatting clean)");
        Ok(())
    } else {
        for p in &problems {
            eprintln!("tidy: {p}");
        }
        bail!("tidy found {} problem(s)", problems.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_crate_without_a_doc_is_reported() {
        let root = std::env::temp_dir().join(format!("actgaze-tidy-{}", std::process::id()));
        for (name, body) in [
            ("good", "//! Owns X.\n//! Must not import Y.\n"),
            ("bad", "pub fn f() {}\n"),
        ] {
            let src = root.join(name).join("src");
            std::fs::create_dir_all(&src).expect("mkdir");
            std::fs::write(root.join(name).join("Cargo.toml"), "").expect("write");
            std::fs::write(src.join("lib.rs"), body).expect("write");
        }
        let problems = check_crate_docs(&root).expect("readable");
        assert_eq!(problems.len(), 1, "{problems:?}");
        assert!(problems[0].contains("bad"));
        std::fs::remove_dir_all(&root).ok();
    }

    #[test]
    fn the_workspace_crates_all_have_docs() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        assert_eq!(
            check_crate_docs(&root).expect("readable"),
            Vec::<String>::new()
        );
    }
}
