//! A policy's closed-loop actions against the expert's command, step by step, for the first
//! `SHOW` (default 2) of N episodes from seed `SEED_START` (default the development seeds,
//! 2000000; never tune on the evaluation seeds), over at most `STEPS` (default 40) steps:
//! where the gripper is, how far the grasp point is, what the policy commands and what the
//! expert would. With `PROBE=1` it also shows, at step 12, how the first
//! action changes when only the state moves by 5 cm, and on grey images (does the policy use
//! its state and its views?).
//!
//! `cargo run --release -p actgaze-eval --example trace -- RUN_DIR [stage1|base|stage3] [N]`
use std::path::PathBuf;
use std::str::FromStr;

use actgaze_core::run::RunLayout;
use actgaze_core::{Condition, ExperimentConfig};
use actgaze_eval::closed_loop::policy_frames;
use actgaze_policy::{Frame, Policy};
use actgaze_sim::{Episode, Observation, VecEnv, expert_command};
use burn::tensor::Device;
use clap::Parser;

/// A policy's closed-loop actions against the expert's command, step by step. The environment
/// sets the rest: `SEED_START` (first seed, default 2000000, the development seeds), `SHOW`
/// (episodes printed, default 2), `STEPS` (at most, default 40), `PROBE=1` (the probes at step
/// 12).
#[derive(Parser)]
struct Args {
    /// The run directory.
    run_dir: PathBuf,
    /// The policy checkpoint to trace (`stage1`, `base`, `stage3`).
    #[arg(default_value = "stage1")]
    checkpoint: String,
    /// Episodes run, on consecutive seeds from `SEED_START`.
    #[arg(value_name = "N", default_value_t = 4)]
    episodes: usize,
}

/// The environment variable `name` parsed, `default` when it is unset or does not parse.
fn env_or<T: FromStr>(name: &str, default: T) -> T {
    std::env::var(name)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args = Args::parse();
    let run = RunLayout::new(&args.run_dir);
    let name = args.checkpoint.as_str();
    let cfg = ExperimentConfig::load(&run.config())?;
    let device = Device::flex();
    let mut policy = Policy::load(
        &run.checkpoint(name),
        &run.checkpoint_meta(name),
        &device,
        0,
    )?
    .with_kernels(cfg.kernels);
    // The development seeds by default; `SEED_START` picks others.
    let start: u64 = env_or("SEED_START", 2_000_000);
    let shown: usize = env_or("SHOW", 2);
    let steps: usize = env_or("STEPS", 40);
    let seeds: Vec<u64> = (0..args.episodes as u64).map(|i| start + i).collect();
    let mut env = VecEnv::new(cfg.task, Condition::Clean, &seeds, &cfg.sim)?;
    let mut obs = env.reset();
    policy.reset();
    let mut t = 0;
    while !env.all_done() && t < steps {
        let frames = policy_frames(&obs);
        if t == 12 && std::env::var("PROBE").is_ok() {
            probe(&mut policy, &obs[0])?;
        }
        let acts = policy.select_action(&frames)?;
        let acts: Vec<[f32; 5]> = acts.iter().map(|a| std::array::from_fn(|k| a[k])).collect();
        for (i, ep) in env.episodes().iter().enumerate().take(shown) {
            if !ep.done() {
                print_step(t, i, ep, &acts[i]);
            }
        }
        obs = env
            .step(&acts)?
            .into_iter()
            .map(|t| t.observation)
            .collect();
        t += 1;
    }
    Ok(())
}

/// Prints the first action the policy predicts for `obs` with the state moved by -5, 0 and
/// +5 cm in x (the mean of 8 draws each), and on grey images.
fn probe(policy: &mut Policy, obs: &Observation) -> Result<(), Box<dyn std::error::Error>> {
    for dx in [-0.05f32, 0.0, 0.05] {
        let mut st = obs.state;
        st[0] += dx;
        let f = Frame {
            images: &obs.images,
            state: &st,
            instruction: &obs.instruction,
        };
        let mut mean = [0.0f32; 5];
        for _ in 0..8 {
            let c = policy.predict_chunk(&[f])?;
            for (m, v) in mean.iter_mut().zip(&c.actions[0][0]) {
                *m += v / 8.0;
            }
        }
        println!("probe state x {dx:+.2}: first action {mean:?}");
    }
    let blank = actgaze_core::MultiViewImage::from_vec(
        3,
        obs.images.side(),
        vec![0.5; obs.images.as_slice().len()],
    )?;
    let f = Frame {
        images: &blank,
        state: &obs.state,
        instruction: &obs.instruction,
    };
    let c = policy.predict_chunk(&[f])?;
    println!("probe grey images: first action {:?}", c.actions[0][0]);
    Ok(())
}

/// Prints step `t` of episode `i`: its phase, the gripper, the grasp point relative to it, the
/// policy's action `act` and the expert's command.
fn print_step(t: usize, i: usize, ep: &Episode, act: &[f32; 5]) {
    let g = ep.gripper();
    let gp = ep.grasp_point();
    let e = expert_command(ep);
    println!(
        "t{t:02} env{i} {:?} g=({:+.3},{:+.3},{:+.3},op{:.2}) to_grasp=({:+.3},{:+.3},{:+.3}) pol=[{:+.3},{:+.3},{:+.3},{:+.2},{:.2}] exp=[{:+.3},{:+.3},{:+.3},{:+.2},{:.0}]",
        ep.phase(),
        g.pos.x,
        g.pos.y,
        g.pos.z,
        g.opening,
        gp.x - g.pos.x,
        gp.y - g.pos.y,
        gp.z - g.pos.z,
        act[0],
        act[1],
        act[2],
        act[3],
        act[4],
        e[0],
        e[1],
        e[2],
        e[3],
        e[4]
    );
}
