//! A policy's closed-loop actions against the expert's command, step by step, for the first
//! `SHOW` (default 2) of N episodes from seed `SEED_START` (default the development seeds,
//! 2000000; never tune on the evaluation seeds), over at most `STEPS` (default 40) steps:
//! where the gripper is, how far the grasp point is, what the policy commands and what the
//! expert would. With `PROBE=1` it also shows, at step 12, how the first
//! action changes when only the state moves by 5 cm, and on grey images (does the policy use
//! its state and its views?).
//!
//! `cargo run --release -p actgaze-eval --example trace -- RUN_DIR [stage1|base|stage3] [N]`
use actgaze_core::run::RunLayout;
use actgaze_core::{Condition, ExperimentConfig};
use actgaze_eval::closed_loop::policy_frames;
use actgaze_policy::{Frame, Policy};
use actgaze_sim::{VecEnv, expert_command};
use burn::tensor::Device;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let Some(dir) = args.get(1) else {
        return Err("usage: trace RUN_DIR [stage1|base|stage3] [episodes]".into());
    };
    let run = RunLayout::new(dir);
    let name = args.get(2).map_or("stage1", String::as_str);
    let n: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(4);
    let cfg = ExperimentConfig::load(&run.config())?;
    let device = Device::flex();
    let mut policy = Policy::load(
        &run.checkpoint(name),
        &run.checkpoint_meta(name),
        &device,
        0,
    )?;
    // The development seeds by default; `SEED_START` picks others.
    let start: u64 = std::env::var("SEED_START")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2_000_000);
    let shown: usize = std::env::var("SHOW")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    let steps: usize = std::env::var("STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(40);
    let seeds: Vec<u64> = (0..n as u64).map(|i| start + i).collect();
    let mut env = VecEnv::new(cfg.task, Condition::Clean, &seeds, &cfg.sim)?;
    let mut obs = env.reset();
    policy.reset();
    let mut t = 0;
    while !env.all_done() && t < steps {
        let frames = policy_frames(&obs);
        if t == 12 && std::env::var("PROBE").is_ok() {
            for dx in [-0.05f32, 0.0, 0.05] {
                let mut st = obs[0].state;
                st[0] += dx;
                let f = Frame {
                    images: &obs[0].images,
                    state: &st,
                    instruction: &obs[0].instruction,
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
                obs[0].images.side(),
                vec![0.5; obs[0].images.as_slice().len()],
            )?;
            let f = Frame {
                images: &blank,
                state: &obs[0].state,
                instruction: &obs[0].instruction,
            };
            let c = policy.predict_chunk(&[f])?;
            println!("probe grey images: first action {:?}", c.actions[0][0]);
        }
        let acts = policy.select_action(&frames)?;
        let acts: Vec<[f32; 5]> = acts.iter().map(|a| std::array::from_fn(|k| a[k])).collect();
        for (i, ep) in env.episodes().iter().enumerate().take(shown) {
            if ep.done() {
                continue;
            }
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
                acts[i][0],
                acts[i][1],
                acts[i][2],
                acts[i][3],
                acts[i][4],
                e[0],
                e[1],
                e[2],
                e[3],
                e[4]
            );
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
