//! The PyTorch twin (`bench/twin.py`) describes the same network as the Rust model: every
//! parameter name and shape, their order and the total, at both sizes of `cargo xtask bench`
//! (`configs/quick.toml` and `configs/bench-probe.toml`). The twin's table is computed without
//! torch (`twin.py describe`), so only `python3` (3.11 or newer, for `tomllib`) is needed. Without
//! it the tests fail and say what is missing; `ACTGAZE_SKIP_TWIN=1` skips them on purpose.

use std::path::Path;
use std::process::Command;

use actgaze_bench::{ParamShape, param_table, policy_config};
use actgaze_core::ExperimentConfig;
use burn::module::Module;
use burn::tensor::Device;
use serde_json::Value;

mod common;
use common::root;

/// The twin's `(table, total)`, or `None` when `ACTGAZE_SKIP_TWIN=1` asks to skip. A missing
/// or too old python3 fails the test with what to install: a test that passes without checking
/// anything would hide a twin that drifted from the model.
fn twin_describe(config: &Path) -> Option<(Vec<ParamShape>, usize)> {
    if std::env::var_os("ACTGAZE_SKIP_TWIN").is_some_and(|v| v == "1") {
        eprintln!("skipped: ACTGAZE_SKIP_TWIN=1");
        return None;
    }
    let probe = Command::new("python3")
        .args(["-c", "import sys, tomllib; sys.exit(0)"])
        .output();
    match probe {
        Err(e) => panic!(
            "python3 is not on PATH ({e}): the twin check needs Python 3.11 or newer (install \
             it, or set ACTGAZE_SKIP_TWIN=1 to skip this test on purpose)"
        ),
        Ok(out) if !out.status.success() => panic!(
            "python3 has no tomllib: the twin check needs Python 3.11 or newer (install it, or \
             set ACTGAZE_SKIP_TWIN=1 to skip this test on purpose)"
        ),
        Ok(_) => {}
    }
    let out = Command::new("python3")
        .arg(root().join("bench/twin.py"))
        .args(["describe", "--config"])
        .arg(config)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "twin.py describe failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).expect("twin.py prints JSON");
    let table = v["params"]
        .as_array()
        .expect("params is an array")
        .iter()
        .map(|p| {
            let name = p[0].as_str().expect("a parameter name").to_string();
            let shape = p[1]
                .as_array()
                .expect("a shape")
                .iter()
                .map(|d| d.as_u64().expect("a dimension") as usize)
                .collect();
            (name, shape)
        })
        .collect();
    let total = v["total"].as_u64().expect("total is a number") as usize;
    Some((table, total))
}

/// Every difference between the Rust table and the twin's, each naming the parameter.
fn differences(rust: &[ParamShape], twin: &[ParamShape]) -> Vec<String> {
    let mut out = Vec::new();
    for (name, shape) in rust {
        match twin.iter().find(|(n, _)| n == name) {
            None => out.push(format!("{name} {shape:?}: missing in the twin")),
            Some((_, s)) if s != shape => {
                out.push(format!("{name}: Rust shape {shape:?}, twin shape {s:?}"))
            }
            Some(_) => {}
        }
    }
    for (name, shape) in twin {
        if !rust.iter().any(|(n, _)| n == name) {
            out.push(format!("{name} {shape:?}: in the twin only"));
        }
    }
    if out.is_empty() {
        let order = |t: &[ParamShape]| t.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
        if order(rust) != order(twin) {
            out.push("the same parameters in another order".into());
        }
    }
    out
}

fn check(config: &str) {
    let path = root().join(config);
    // Loading validates the config (as `cargo xtask train --config` does).
    let cfg = ExperimentConfig::load(&path).expect("the config loads and validates");
    let Some((twin, twin_total)) = twin_describe(&path) else {
        return;
    };
    let net = policy_config(&cfg)
        .init(&Device::flex())
        .expect("the config builds a network");
    let rust = param_table(&net);
    let diffs = differences(&rust, &twin);
    assert!(
        diffs.is_empty(),
        "{config}: the twin differs from the Rust model:\n  {}",
        diffs.join("\n  ")
    );
    assert_eq!(twin_total, net.num_params(), "{config}: parameter totals");
    eprintln!(
        "{config}: {} parameters in {} tensors, the same in both",
        twin_total,
        rust.len()
    );
}

#[test]
fn the_twin_matches_the_quick_preset() {
    check("configs/quick.toml");
}

#[test]
fn the_twin_matches_the_probe() {
    check("configs/bench-probe.toml");
}

#[test]
fn a_mismatch_names_the_parameter() {
    let rust: Vec<ParamShape> = vec![
        ("expert.pos".into(), vec![8, 64]),
        ("expert.action_out.bias".into(), vec![5]),
    ];
    let mut twin = rust.clone();
    assert!(differences(&rust, &twin).is_empty());
    twin[0].1 = vec![50, 64];
    let d = differences(&rust, &twin);
    assert_eq!(d.len(), 1);
    assert!(
        d[0].contains("expert.pos") && d[0].contains("[50, 64]"),
        "{d:?}"
    );
    twin[0].1 = vec![8, 64];
    twin.push(("expert.extra".into(), vec![1]));
    twin.swap(0, 1);
    let d = differences(&rust, &twin);
    assert_eq!(d, vec!["expert.extra [1]: in the twin only".to_string()]);
    twin.pop();
    assert_eq!(
        differences(&rust, &twin),
        vec!["the same parameters in another order".to_string()]
    );
}
