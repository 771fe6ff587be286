//! Timing of the three training stages and of inference at the quick preset's size
//! (configs/quick.toml: 3 views of 64 px, batch 16), on real demonstration batches from a small
//! dataset generated in memory (4 episodes of the preset's task):
//!
//! 1. a Stage I step (forward + backward + global clip + AdamW), beside a large matmul on the
//!    same backend (achieved GFLOP/s against the matmul's);
//! 2. a Stage II step (counterfactual relevance on the frozen policy, gaze head forward, backward
//!    and step) against a clean forward pass of the same batch and against the Stage I step,
//!    with the relevance estimate's parts timed separately (clean tokens, masked views, host
//!    blur, blurred views, the batched loss over all variants);
//! 3. a Stage III step with PCGrad against one without;
//! 4. chunk inference at batch 1 and 50, and the cached prefix against recomputing it.
//!
//! Cases that are compared run in the same process, alternating in rounds (the starting case
//! rotates every round) so that machine drift cancels; each is reported as the median
//! per-iteration wall time, and comparisons as ratios. Nothing is asserted. The measurement code
//! is `actgaze_bench`, which `cargo xtask bench` (against the PyTorch twin) also runs.
//!
//! `cargo bench -p actgaze-bench --bench stages`. Environment: `ACTGAZE_BENCH_ROUNDS` (default
//! 5) and `ACTGAZE_BENCH_ITERS` (iterations per case and round, default 2). Writes
//! `target/bench-stages.json` (or under `CARGO_TARGET_DIR`).

use std::error::Error;
use std::path::{Path, PathBuf};
use std::time::Instant;

use actgaze_bench::{Case, Fixture, MATMUL_N, RelevanceParts, Timing, alternate, matmul, median};
use actgaze_core::ExperimentConfig;
use actgaze_train::VIEWS;
use burn::tensor::Device;
use serde_json::{Value, json};

// As in the product's binary (xtask): training allocates and frees many short-lived tensors.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// The batch of the second inference latency.
const BIG_BATCH: usize = 50;

type BenchResult<T> = Result<T, Box<dyn Error>>;

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .filter(|&v| v > 0)
        .unwrap_or(default)
}

fn medians(t: Vec<Timing>) -> Vec<f64> {
    t.iter().map(Timing::median).collect()
}

fn target_dir() -> PathBuf {
    std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../target"))
}

/// The medians of every timed case (seconds), and the rates derived from them.
#[derive(Debug, Clone, Copy)]
struct Medians {
    /// Stage I step, Stage II step, clean forward, data batch, matmul (group 1).
    s1: f64,
    s2: f64,
    fwd: f64,
    data_batch: f64,
    mm: f64,
    /// Within the Stage II step: the relevance estimate (with context) and the gaze head.
    rel: f64,
    head_s: f64,
    /// The relevance estimate's parts (group 2).
    parts: RelevanceParts,
    /// Stage III with PCGrad and with the plain sum (group 3).
    s3_pc: f64,
    s3_plain: f64,
    /// Inference at batch 1 cached and uncached, at [`BIG_BATCH`] cached (group 4).
    inf1: f64,
    inf1_unc: f64,
    inf50: f64,
    /// The Stage I step's achieved GFLOP/s and the matmul's.
    achieved: f64,
    matmul_gflops: f64,
}

/// How the bench ran: rounds and iterations, and the machine's parallelism.
#[derive(Debug, Clone, Copy)]
struct RunInfo {
    rounds: usize,
    iters: usize,
    nproc: usize,
    threads: usize,
}

fn main() -> BenchResult<()> {
    // The harness's per-group lines are tracing events: print them as bare lines.
    tracing_subscriber::fmt()
        .without_time()
        .with_level(false)
        .with_target(false)
        .with_ansi(false)
        .init();
    let started = Instant::now();
    let run = RunInfo {
        rounds: env_usize("ACTGAZE_BENCH_ROUNDS", 5),
        iters: env_usize("ACTGAZE_BENCH_ITERS", 2),
        nproc: std::thread::available_parallelism().map_or(1, |n| n.get()),
        threads: rayon::current_num_threads(),
    };
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let cfg = ExperimentConfig::load(&root.join("configs/quick.toml"))?;

    let t = Instant::now();
    let device = Device::flex();
    let fx = Fixture::new(cfg.clone(), device.clone())?;
    eprintln!(
        "data: {} episodes of {} ({} training frames) generated in {:.1} s",
        actgaze_bench::EPISODES,
        cfg.task,
        fx.data.train_frames().len(),
        t.elapsed().as_secs_f64()
    );
    let m = measure(&fx, &device, run)?;
    print_table(&fx, run, &m);

    let report = report_json(&fx, run, &m, started);
    let dir = target_dir();
    std::fs::create_dir_all(&dir)?;
    let path = dir.join("bench-stages.json");
    std::fs::write(&path, serde_json::to_string_pretty(&report)? + "\n")?;
    println!(
        "wrote {} ({:.0} s in all)",
        path.display(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Times the four groups, each alternating its cases in rounds.
fn measure(fx: &Fixture, device: &Device, run: RunInfo) -> BenchResult<Medians> {
    let RunInfo { rounds, iters, .. } = run;
    // ---- Group 1: Stage I step, Stage II step, clean forward, data batch, large matmul. ----
    // (relevance estimate incl. context, gaze head forward/backward/step) seconds per step.
    let mut stage2_parts: Vec<(f64, f64)> = Vec::new();
    let mut stage2 = fx.stage2_step()?;
    let g1 = medians(alternate(
        "stages I/II",
        vec![
            Case::new("stage1 step", fx.stage1_step()),
            Case::new("stage2 step", || stage2_parts.push(stage2())),
            Case::new("clean forward", fx.clean_forward()),
            Case::new("data batch", fx.data_batch()),
            Case::new("matmul 1024^3", matmul(MATMUL_N, device)),
        ],
        rounds,
        iters,
    ));
    let [s1, s2, fwd, data_batch, mm] = [g1[0], g1[1], g1[2], g1[3], g1[4]];
    // The warm-up iteration is the first entry; medians over the measured ones.
    let measured = &stage2_parts[1.min(stage2_parts.len())..];
    let rel = median(&measured.iter().map(|p| p.0).collect::<Vec<_>>());
    let head_s = median(&measured.iter().map(|p| p.1).collect::<Vec<_>>());

    // ---- Group 2: where the relevance estimate's time goes (its parts, from public pieces). ----
    let parts = fx.relevance_parts(rounds, iters)?;

    // ---- Group 3: Stage III with PCGrad against without. ----
    let g3 = medians(alternate(
        "stage III",
        vec![
            Case::new("stage3 step, PCGrad", fx.stage3_step(true)?),
            Case::new("stage3 step, plain sum", fx.stage3_step(false)?),
        ],
        rounds,
        iters,
    ));
    let (s3_pc, s3_plain) = (g3[0], g3[1]);

    // ---- Group 4: inference, batch 1 cached / uncached, batch 50 cached. ----
    let gi = medians(alternate(
        "inference",
        vec![
            Case::new("sample, batch 1", fx.sample(1, true)?),
            Case::new("sample_uncached, batch 1", fx.sample(1, false)?),
            Case::new("sample, batch 50", fx.sample(BIG_BATCH, true)?),
        ],
        rounds,
        iters + 1,
    ));
    let (inf1, inf1_unc, inf50) = (gi[0], gi[1], gi[2]);

    let train_gflop = fx.train_step_gflop();
    Ok(Medians {
        s1,
        s2,
        fwd,
        data_batch,
        mm,
        rel,
        head_s,
        parts,
        s3_pc,
        s3_plain,
        inf1,
        inf1_unc,
        inf50,
        achieved: train_gflop / s1,
        matmul_gflops: actgaze_bench::matmul_gflops(MATMUL_N, mm),
    })
}

/// Milliseconds of `s` seconds.
fn ms(s: f64) -> f64 {
    s * 1e3
}

/// One row of the table: the median in ms and, where given, a ratio and what it is of.
fn row(name: &str, s: f64, ratio: Option<(f64, &str)>) {
    match ratio {
        Some((r, of)) => println!("{name:<46} {:>10.1} {r:>9.2}x  {of}", ms(s)),
        None => println!("{name:<46} {:>10.1}", ms(s)),
    }
}

/// Prints the table: the setup's lines, then one row per measure.
fn print_table(fx: &Fixture, run: RunInfo, m: &Medians) {
    print_header(fx, run);
    print_stage1(fx, m);
    print_stage2(m);
    row("data batch (sample + decode + upload)", m.data_batch, None);
    print_stage3(m);
    print_inference(fx, m);
}

/// The preset, backend and model size, and the table's column headings.
fn print_header(fx: &Fixture, run: RunInfo) {
    let RunInfo { nproc, threads, .. } = run;
    let (side, batch_size, spec, params) = (
        fx.cfg.sim.image_side,
        fx.batch_size(),
        &fx.spec,
        fx.params(),
    );
    let flops = fx.net_cfg.flops();
    println!();
    println!(
        "actgaze-train stages bench: quick preset, {VIEWS} views of {side} px, batch {batch_size}, \
         K = {}, backend flex, {threads} rayon threads, nproc {nproc}",
        spec.k
    );
    println!(
        "parameters {params}; estimated GFLOP/sample: forward {:.4}, train step {:.4}, inference chunk {:.4}",
        flops.train_forward as f64 / 1e9,
        flops.train_step as f64 / 1e9,
        flops.inference as f64 / 1e9
    );
    println!("{:<46} {:>10} {:>10}", "measure", "ms", "ratio");
}

/// The Stage I step with its throughput, the matmul, and the clean forward.
fn print_stage1(fx: &Fixture, m: &Medians) {
    let Medians {
        s1,
        mm,
        fwd,
        achieved,
        matmul_gflops,
        ..
    } = *m;
    let b = fx.batch_size() as f64;
    row("Stage I step (fwd+bwd+clip+AdamW)", s1, None);
    println!("{:<46} {:>10.1}", "  samples/s", b / s1);
    println!(
        "{:<46} {:>10.2}   {:.1}% of matmul",
        "  achieved GFLOP/s",
        achieved,
        100.0 * achieved / matmul_gflops
    );
    row(&format!("matmul {MATMUL_N}^3 f32"), mm, None);
    println!("{:<46} {:>10.2}", "  matmul GFLOP/s", matmul_gflops);
    row("clean forward (net.loss, inference)", fwd, None);
}

/// The Stage II step against the clean forward and Stage I, its relevance estimate with the
/// estimate's parts, and its gaze-head step.
fn print_stage2(m: &Medians) {
    let Medians {
        s1,
        s2,
        fwd,
        rel,
        head_s,
        ..
    } = *m;
    row("Stage II step", s2, Some((s2 / fwd, "of clean forward")));
    row("", s2, Some((s2 / s1, "of Stage I step")));
    row(
        "  relevance estimate (+context)",
        rel,
        Some((rel / fwd, "of clean forward")),
    );
    print_relevance_parts(&m.parts);
    row(
        "  gaze head fwd+bwd+step",
        head_s,
        Some((head_s / s2, "of Stage II step")),
    );
}

/// The relevance estimate's parts, each against the clean forward of their own rotation.
fn print_relevance_parts(parts: &RelevanceParts) {
    println!(
        "  its parts, timed in their own rotation with a clean forward of {:.1} ms:",
        ms(parts.clean_forward)
    );
    row(
        "    clean vision tokens (encode_vision)",
        parts.clean_encode,
        Some((parts.clean_encode / parts.clean_forward, "of clean forward")),
    );
    row(
        "    masked views (encode once, splice)",
        parts.masked,
        Some((parts.masked / parts.clean_forward, "of clean forward")),
    );
    row(
        "    host blur of V*K*B views",
        parts.blur,
        Some((parts.blur / parts.clean_forward, "of clean forward")),
    );
    row(
        "    blurred views (encode_views, splice)",
        parts.blurred_encode,
        Some((
            parts.blurred_encode / parts.clean_forward,
            "of clean forward",
        )),
    );
    row(
        "    batched expert loss (1+V+V*K variants)",
        parts.variants_loss,
        Some((
            parts.variants_loss / parts.clean_forward,
            "of clean forward",
        )),
    );
    row(
        "    the same, every variant's prefix re-encoded",
        parts.variants_loss_full_prefix,
        Some((
            parts.variants_loss_full_prefix / parts.variants_loss,
            "of spliced keys",
        )),
    );
}

/// The Stage III step, plain and with PCGrad.
fn print_stage3(m: &Medians) {
    let Medians {
        s1,
        s3_pc,
        s3_plain,
        ..
    } = *m;
    row("Stage III step, plain sum", s3_plain, None);
    row(
        "Stage III step, PCGrad",
        s3_pc,
        Some((s3_pc / s3_plain, "of plain sum")),
    );
    row("", s3_pc, Some((s3_pc / s1, "of Stage I step")));
}

/// Chunk inference at batch 1 cached and uncached, and at [`BIG_BATCH`].
fn print_inference(fx: &Fixture, m: &Medians) {
    let Medians {
        inf1,
        inf1_unc,
        inf50,
        ..
    } = *m;
    row(
        &format!(
            "inference chunk, batch 1, {} steps, cached",
            fx.cfg.policy.inference_steps
        ),
        inf1,
        None,
    );
    row(
        "inference chunk, batch 1, uncached",
        inf1_unc,
        Some((inf1_unc / inf1, "of cached")),
    );
    row(
        &format!("inference chunk, batch {BIG_BATCH}, cached"),
        inf50,
        Some((inf50 / inf1, "of batch 1")),
    );
    println!(
        "{:<46} {:>10.2}",
        "  per sample at batch 50",
        ms(inf50) / BIG_BATCH as f64
    );
}

/// `bench-stages.json`: the setup, every median in ms, and the ratios.
fn report_json(fx: &Fixture, run: RunInfo, m: &Medians, started: Instant) -> Value {
    let Medians {
        s1,
        s2,
        fwd,
        data_batch,
        mm,
        rel,
        head_s,
        parts,
        s3_pc,
        s3_plain,
        inf1,
        inf1_unc,
        inf50,
        achieved,
        matmul_gflops,
    } = *m;
    let RunInfo {
        rounds,
        iters,
        nproc,
        threads,
    } = run;
    let (side, batch_size, spec, params) = (
        fx.cfg.sim.image_side,
        fx.batch_size(),
        &fx.spec,
        fx.params(),
    );
    let flops = fx.net_cfg.flops();
    let b = batch_size as f64;
    json!({
        "bench": "actgaze-train/stages",
        "preset": fx.cfg.name,
        "backend": "flex",
        "nproc": nproc,
        "rayon_threads": threads,
        "views": VIEWS,
        "image_side": side,
        "batch": batch_size,
        "k": spec.k,
        "rounds": rounds,
        "iters_per_round": iters,
        "params": params,
        "flops_per_sample": {
            "train_forward": flops.train_forward,
            "train_step": flops.train_step,
            "inference": flops.inference,
        },
        "ms": {
            "stage1_step": ms(s1),
            "stage2_step": ms(s2),
            "stage2_relevance": ms(rel),
            "stage2_head": ms(head_s),
            "relevance_parts_clean_forward": ms(parts.clean_forward),
            "relevance_clean_encode": ms(parts.clean_encode),
            "relevance_masked_views": ms(parts.masked),
            "relevance_host_blur": ms(parts.blur),
            "relevance_blurred_encode": ms(parts.blurred_encode),
            "relevance_variants_loss": ms(parts.variants_loss),
            "relevance_variants_loss_full_prefix": ms(parts.variants_loss_full_prefix),
            "clean_forward": ms(fwd),
            "data_batch": ms(data_batch),
            "stage3_pcgrad": ms(s3_pc),
            "stage3_plain": ms(s3_plain),
            "matmul_1024": ms(mm),
            "inference_b1_cached": ms(inf1),
            "inference_b1_uncached": ms(inf1_unc),
            "inference_b50_cached": ms(inf50),
        },
        "stage1_samples_per_s": b / s1,
        "stage1_gflops": achieved,
        "matmul_gflops": matmul_gflops,
        "ratios": {
            "stage1_gflops_of_matmul": achieved / matmul_gflops,
            "stage2_over_clean_forward": s2 / fwd,
            "stage2_relevance_over_clean_forward": rel / fwd,
            "stage2_over_stage1": s2 / s1,
            "stage3_pcgrad_over_plain": s3_pc / s3_plain,
            "stage3_pcgrad_over_stage1": s3_pc / s1,
            "inference_uncached_over_cached": inf1_unc / inf1,
            "inference_b50_over_b1": inf50 / inf1,
            "relevance_parts_over_clean_forward": {
                "clean_encode": parts.clean_encode / parts.clean_forward,
                "masked_views": parts.masked / parts.clean_forward,
                "host_blur": parts.blur / parts.clean_forward,
                "blurred_encode": parts.blurred_encode / parts.clean_forward,
                "variants_loss": parts.variants_loss / parts.clean_forward,
                "variants_loss_full_prefix": parts.variants_loss_full_prefix / parts.clean_forward,
            },
        },
        "wall_s": started.elapsed().as_secs_f64(),
    })
}
