//! Timing of the policy at the quick preset's size (configs/quick.toml; 3 views, state and
//! action dimension 5 as in actgaze-sim): a training step (forward + backward + AdamW) at batch
//! 16, a no-grad forward, and chunk inference at batch 1 with the prefix cached against
//! recomputing it every step. Prints medians and ratios; nothing is asserted.
//!
//! `cargo bench -p actgaze-policy --bench policy` (add `--profile dev` to reuse the test build).
//! `ACTGAZE_BENCH_ITERS` sets the measured iterations (default 5).

use std::time::Instant;

use actgaze_core::ExperimentConfig;
use actgaze_policy::{FlowSample, LanguageTokens, Observation, PolicyNetConfig, Tokenizer};
use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Distribution, Tensor};
use rand::SeedableRng;

const VIEWS: usize = 3;
const STATE: usize = 5;
const ACTION: usize = 5;
const INSTRUCTIONS: [&str; 4] = [
    "insert the straw into the cup",
    "insert the hose into the opening",
    "assemble the lego brick onto its mate",
    "plug the connector into the socket",
];

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Process CPU time (user + system) in seconds, from `/proc/self/stat` (Linux; 0 elsewhere).
/// Under contention from other processes it is a steadier measure than wall time.
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    let after = stat.rsplit(')').next().unwrap_or("");
    let fields: Vec<&str> = after.split_whitespace().collect();
    let ticks = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    (ticks(11) + ticks(12)) / 100.0
}

/// Median wall seconds per call, and mean CPU seconds per call.
fn time<F: FnMut()>(iters: usize, mut f: F) -> f64 {
    f(); // warm-up
    let cpu0 = cpu_seconds();
    let wall = median(
        (0..iters)
            .map(|_| {
                let start = Instant::now();
                f();
                start.elapsed().as_secs_f64()
            })
            .collect(),
    );
    let cpu = (cpu_seconds() - cpu0) / iters as f64;
    println!(
        "    (median wall {:.1} ms, mean CPU time {:.1} ms per call)",
        wall * 1e3,
        cpu * 1e3
    );
    wall
}

fn observation(
    cfg: &PolicyNetConfig,
    tokenizer: &Tokenizer,
    batch: usize,
    device: &Device,
) -> Observation {
    let s = cfg.image_side;
    let texts: Vec<&str> = (0..batch).map(|i| INSTRUCTIONS[i % 4]).collect();
    let language: LanguageTokens = tokenizer.encode_batch(&texts, device);
    Observation {
        images: Tensor::random(
            [batch, VIEWS, 3, s, s],
            Distribution::Uniform(0.0, 1.0),
            device,
        ),
        state: Tensor::random([batch, STATE], Distribution::Normal(0.0, 1.0), device),
        language,
    }
}

fn main() {
    let iters = std::env::var("ACTGAZE_BENCH_ITERS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/quick.toml");
    let exp = ExperimentConfig::load(&path).expect("configs/quick.toml loads");
    let tokenizer = Tokenizer::fit(&INSTRUCTIONS, exp.policy.max_language_tokens);
    let cfg = PolicyNetConfig::from_experiment(&exp, VIEWS, STATE, ACTION, tokenizer.vocab_size());
    let batch = exp.stage1.optim.batch_size;
    let flops = cfg.flops();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);

    let device = Device::flex().autodiff();
    device.seed(0);
    let mut net = cfg.init(&device).expect("quick config is valid");
    println!(
        "quick preset: {VIEWS} views of {} px, batch {batch}",
        cfg.image_side
    );
    println!(
        "parameters: {} (ViT {}, language/state/prefix layers {}, action expert {})",
        net.num_params(),
        net.prefix.vit.num_params(),
        net.prefix.num_params() - net.prefix.vit.num_params(),
        net.expert.num_params()
    );
    println!(
        "estimated forward GFLOP/sample: vision {:.4}, prefix {:.4}, expert step {:.4}; train step {:.4}, inference chunk {:.4}",
        flops.vision as f64 / 1e9,
        flops.prefix as f64 / 1e9,
        flops.expert_step as f64 / 1e9,
        flops.train_step as f64 / 1e9,
        flops.inference as f64 / 1e9
    );

    let obs = observation(&cfg, &tokenizer, batch, &device);
    let actions = Tensor::<3>::random(
        [batch, cfg.policy.chunk, ACTION],
        Distribution::Normal(0.0, 1.0),
        &device,
    );
    let flow = FlowSample::draw(actions, &cfg.policy, &mut rng).expect("valid Beta");
    let mut optim = AdamWConfig::new().init();
    let step = time(iters, || {
        let loss = net.loss(&obs, &flow).expect("loss").mean();
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(1e-4, net.clone(), grads);
        let _ = net.prefix.vit.num_params();
    });
    let gflops = flops.train_step as f64 * batch as f64 / step / 1e9;
    println!(
        "train step (forward+backward+AdamW), batch {batch}: {:.1} ms, {:.1} samples/s, {gflops:.2} GFLOP/s achieved",
        step * 1e3,
        batch as f64 / step
    );

    let inference = net.valid();
    let plain = device.clone().without_autodiff();
    let obs_plain = observation(&cfg, &tokenizer, batch, &plain);
    let flow_plain = FlowSample::draw(
        Tensor::random(
            [batch, cfg.policy.chunk, ACTION],
            Distribution::Normal(0.0, 1.0),
            &plain,
        ),
        &cfg.policy,
        &mut rng,
    )
    .expect("valid Beta");
    let forward = time(iters, || {
        let l = inference.loss(&obs_plain, &flow_plain).expect("loss");
        let _ = l.per_sample.try_into_vec_as::<f32>();
    });
    println!("forward (no grad), batch {batch}: {:.1} ms", forward * 1e3);

    let one = observation(&cfg, &tokenizer, 1, &plain);
    let noise = Tensor::<3>::random(
        [1, cfg.policy.chunk, ACTION],
        Distribution::Normal(0.0, 1.0),
        &plain,
    );
    let cached = time(iters, || {
        let _ = inference
            .sample(&one, noise.clone())
            .expect("sample")
            .actions
            .try_into_vec_as::<f32>();
    });
    let uncached = time(iters, || {
        let _ = inference
            .sample_uncached(&one, noise.clone())
            .expect("sample")
            .actions
            .try_into_vec_as::<f32>();
    });
    println!(
        "inference chunk, batch 1, {} steps: cached prefix {:.1} ms, uncached {:.1} ms, ratio uncached/cached {:.2}",
        cfg.policy.inference_steps,
        cached * 1e3,
        uncached * 1e3,
        uncached / cached
    );
}
