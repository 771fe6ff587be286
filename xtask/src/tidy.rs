//! `cargo xtask tidy`: repository hygiene checks that CI runs: crate docs, formatting, the
//! relative links of the documentation, and no absolute path of a machine in a tracked file.

use std::path::{Path, PathBuf};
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

/// The documentation whose relative links must resolve: README.md, ARCHITECTURE.md,
/// CHANGELOG.md, bench/README.md and every page of docs/.
fn doc_pages(root: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut pages: Vec<PathBuf> = [
        "README.md",
        "ARCHITECTURE.md",
        "CHANGELOG.md",
        "bench/README.md",
    ]
    .iter()
    .map(|p| root.join(p))
    .filter(|p| p.is_file())
    .collect();
    let docs = root.join("docs");
    if docs.is_dir() {
        for entry in std::fs::read_dir(&docs).with_context(|| format!("read {}", docs.display()))? {
            let path = entry?.path();
            if path.extension().is_some_and(|e| e == "md") {
                pages.push(path);
            }
        }
    }
    pages.sort();
    Ok(pages)
}

/// The targets of the Markdown links `[text](target)` of `text` outside code blocks and code
/// spans that point into the repository: not a URL, not a bare `#anchor`; the `#anchor` and a
/// `"title"` are cut off.
fn relative_links(text: &str) -> Vec<(usize, String)> {
    let mut links = Vec::new();
    let mut fenced = false;
    for (n, line) in text.lines().enumerate() {
        if line.trim_start().starts_with("```") {
            fenced = !fenced;
            continue;
        }
        if fenced {
            continue;
        }
        // Code spans hold examples, not links.
        let prose: String = line.split('`').step_by(2).collect::<Vec<_>>().join(" ");
        let mut rest = prose.as_str();
        while let Some(i) = rest.find("](") {
            rest = &rest[i + 2..];
            let Some(end) = rest.find(')') else { break };
            let target = rest[..end].split_whitespace().next().unwrap_or("");
            let target = target.split('#').next().unwrap_or("");
            let external = target.contains("://") || target.starts_with("mailto:");
            if !target.is_empty() && !external {
                links.push((n + 1, target.to_string()));
            }
            rest = &rest[end..];
        }
    }
    links
}

/// Every relative link of the documentation that points at no file or directory.
pub fn check_links(root: &Path) -> anyhow::Result<Vec<String>> {
    let mut problems = Vec::new();
    for page in doc_pages(root)? {
        let text =
            std::fs::read_to_string(&page).with_context(|| format!("read {}", page.display()))?;
        let dir = page.parent().unwrap_or(root);
        for (line, target) in relative_links(&text) {
            if !dir.join(&target).exists() {
                let shown = page.strip_prefix(root).unwrap_or(&page);
                problems.push(format!(
                    "{}:{line}: the link `{target}` points at no file",
                    shown.display()
                ));
            }
        }
    }
    Ok(problems)
}

/// The beginnings of absolute paths that belong to one machine (home and work directories),
/// spelled in pieces so that this file does not name them.
fn machine_prefixes() -> Vec<String> {
    ["home", "Users", "root", "work", "mnt", "srv"]
        .iter()
        .map(|d| format!("/{d}/"))
        .collect()
}

/// Where `text` names an absolute path of a machine: one of [`machine_prefixes`] at the start
/// of a path (not inside a longer relative path, which the tests show), or `checkout`, the
/// directory this clone sits in.
fn machine_paths(text: &str, checkout: &str) -> Vec<(usize, String)> {
    let prefixes = machine_prefixes();
    let mut hits = Vec::new();
    for (n, line) in text.lines().enumerate() {
        if !checkout.is_empty() && line.contains(checkout) {
            hits.push((n + 1, checkout.to_string()));
            continue;
        }
        for prefix in &prefixes {
            let mut from = 0;
            while let Some(i) = line[from..].find(prefix.as_str()) {
                let at = from + i;
                let before = line[..at].chars().next_back();
                let starts_path =
                    before.is_none_or(|c| !(c.is_alphanumeric() || "._-/~$".contains(c)));
                if starts_path {
                    let end = line[at..]
                        .find(|c: char| c.is_whitespace() || "\"'`)>,;".contains(c))
                        .map_or(line.len(), |e| at + e);
                    hits.push((n + 1, line[at..end].to_string()));
                }
                from = at + prefix.len();
            }
        }
    }
    hits
}

/// Every tracked text file that names an absolute path of a machine.
pub fn check_machine_paths(root: &Path) -> anyhow::Result<Vec<String>> {
    let output = Command::new("git")
        .args(["ls-files", "-z"])
        .current_dir(root)
        .output()
        .context("run `git ls-files`")?;
    if !output.status.success() {
        bail!("`git ls-files` failed in {}", root.display());
    }
    let checkout = root
        .canonicalize()
        .map(|p| p.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut problems = Vec::new();
    for name in output.stdout.split(|&b| b == 0).filter(|n| !n.is_empty()) {
        let name = String::from_utf8_lossy(name);
        let Ok(text) = std::fs::read_to_string(root.join(name.as_ref())) else {
            continue; // binary or removed in the work tree
        };
        for (line, path) in machine_paths(&text, &checkout) {
            problems.push(format!(
                "{name}:{line}: `{path}` is a path of one machine; use a relative path or an \
                 environment variable with a documented default"
            ));
        }
    }
    Ok(problems)
}

/// Runs all tidy checks from the workspace root.
pub fn run(root: &Path) -> anyhow::Result<()> {
    let mut problems = check_crate_docs(root)?;
    problems.extend(check_links(root)?);
    problems.extend(check_machine_paths(root)?);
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
        println!(
            "tidy: ok (crate docs present, formatting clean, links resolve, no machine paths)"
        );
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
    fn links_are_found_outside_code_and_urls_are_skipped() {
        let text = "See [the guide](docs/a.md#part) and [site](https://x.org/a).\n\
                    `[not](code.md)` and [b](b.md \"title\")\n\
                    ```\n[fenced](f.md)\n```\n[anchor](#top)\n";
        let links: Vec<String> = relative_links(text).into_iter().map(|(_, t)| t).collect();
        assert_eq!(links, ["docs/a.md", "b.md"]);
    }

    #[test]
    fn a_broken_link_is_reported_with_its_page_and_line() {
        let root = std::env::temp_dir().join(format!("actgaze-tidy-links-{}", std::process::id()));
        std::fs::create_dir_all(root.join("docs")).expect("mkdir");
        std::fs::write(
            root.join("README.md"),
            "[ok](docs/a.md)\n[gone](docs/gone.md)\n",
        )
        .expect("write");
        std::fs::write(root.join("docs/a.md"), "[up](../README.md)\n").expect("write");
        let problems = check_links(&root).expect("readable");
        assert_eq!(problems.len(), 1, "{problems:?}");
        assert!(problems[0].starts_with("README.md:2:"), "{problems:?}");
        assert!(problems[0].contains("docs/gone.md"));
        std::fs::remove_dir_all(&root).ok();
    }

    #[test]
    fn machine_paths_are_found_and_relative_ones_are_not() {
        let home = format!("/{}/someone/actgaze", "home");
        let work = format!("/{}/", "work");
        let text = format!("venv in {home}/venv\nruns{work}x and .{work}y\n$HOME/.cache\n");
        let hits = machine_paths(&text, "");
        assert_eq!(hits, [(1, format!("{home}/venv"))]);
        let checkout = format!("/{}/clone", "opt");
        assert_eq!(
            machine_paths(&format!("at {checkout}/x"), &checkout).len(),
            1
        );
    }

    #[test]
    fn the_repository_has_no_broken_links_and_no_machine_paths() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        assert_eq!(check_links(&root).expect("readable"), Vec::<String>::new());
        assert_eq!(
            check_machine_paths(&root).expect("git ls-files"),
            Vec::<String>::new()
        );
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
