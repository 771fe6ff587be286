//! Calibration sweep: the noise-free expert command plus Gaussian per-axis position noise of
//! sigma (mm) on every executed step, at both difficulty levels; success per task over 200 seeds.
//! `cargo run --release -p actgaze-sim --example oracle_sweep`
use actgaze_core::config::{Difficulty, SimConfig};
use actgaze_core::{Condition, TaskName};
use actgaze_sim::{Episode, Status, expert_command};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

fn main() {
    for (name, difficulty) in [
        ("paper", Difficulty::Paper),
        ("default", Difficulty::default()),
    ] {
        let cfg = SimConfig {
            difficulty,
            ..SimConfig::default()
        };
        for sigma_mm in [0.5f32, 1.0, 1.5, 2.0] {
            let mut line = format!("{name:>12} sigma {sigma_mm} mm:");
            for task in TaskName::ALL {
                let mut ok = 0;
                for seed in 0..200u64 {
                    let mut rng = ChaCha8Rng::seed_from_u64(seed);
                    let n = Normal::new(0.0f32, sigma_mm * 1e-3).expect("sigma > 0");
                    let mut ep = Episode::new(task, Condition::Clean, 1_000_000 + seed, &cfg);
                    while !ep.done() {
                        let mut a = expert_command(&ep);
                        for v in a.iter_mut().take(3) {
                            *v += n.sample(&mut rng);
                        }
                        ep.step(&a);
                    }
                    ok += usize::from(ep.status() == Status::Success);
                }
                line += &format!(" {task} {:.0}%", ok as f32 / 2.0);
            }
            println!("{line}");
        }
    }
}
