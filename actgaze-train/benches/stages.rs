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
//! per-iteration wall time, and comparisons as ratios. Nothing is asserted.
//!
//! `cargo bench -p actgaze-train --bench stages`. Environment: `ACTGAZE_BENCH_ROUNDS` (default
//! 5) and `ACTGAZE_BENCH_ITERS` (iterations per case and round, default 2). Writes
//! `target/bench-stages.json` (or under `CARGO_TARGET_DIR`).

use std::error::Error;
use std::path::{Path, PathBuf};
use std::time::Instant;

use actgaze_core::{ExperimentConfig, Intervention, MultiViewImage};
use actgaze_gaze::{GazeHead, GazeHeadConfig, alignment_loss};
use actgaze_policy::{FlowSample, PolicyNet, PolicyNetConfig, TokenObservation};
use actgaze_sim::{ACTION_DIM, Dataset, STATE_DIM};
use actgaze_train::VIEWS;
use actgaze_train::data::{DemoData, TrainBatch};
use actgaze_train::grads::clip_global_norm;
use actgaze_train::pcgrad::pcgrad;
use actgaze_train::policy_stage::{Alignment, make_optimizer};
use actgaze_train::relevance::{InterventionSpec, estimate};
use actgaze_train::schedule::learning_rate;
use actgaze_train::stage2::{RelevanceBatch, gaze_loss};
use actgaze_vision::splice_view;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;

// As in the product's binary (xtask): training allocates and frees many short-lived tensors.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// Episodes of the in-memory demonstration dataset.
const EPISODES: usize = 4;
/// The batch of the second inference latency.
const BIG_BATCH: usize = 50;
/// Side of the square matmul that stands for the backend's peak.
const MATMUL_N: usize = 1024;

type BenchResult<T> = Result<T, Box<dyn Error>>;

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .filter(|&v| v > 0)
        .unwrap_or(default)
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 {
        return f64::NAN;
    }
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// One timed case: a closure that runs one iteration (and waits for its result).
struct Case<'a> {
    name: &'static str,
    run: Box<dyn FnMut() + 'a>,
    times: Vec<f64>,
}

impl<'a> Case<'a> {
    fn new(name: &'static str, run: impl FnMut() + 'a) -> Self {
        Case {
            name,
            run: Box::new(run),
            times: Vec::new(),
        }
    }
}

/// Runs every case once as warm-up, then `rounds` rounds of `iters` iterations of each case,
/// the starting case rotating every round. Returns the median seconds per iteration by case.
fn alternate(group: &str, mut cases: Vec<Case<'_>>, rounds: usize, iters: usize) -> Vec<f64> {
    let started = Instant::now();
    for case in &mut cases {
        (case.run)();
    }
    let n = cases.len();
    for round in 0..rounds {
        for j in 0..n {
            let case = &mut cases[(round + j) % n];
            for _ in 0..iters {
                let t = Instant::now();
                (case.run)();
                case.times.push(t.elapsed().as_secs_f64());
            }
        }
    }
    let medians: Vec<f64> = cases.iter().map(|c| median(&c.times)).collect();
    eprintln!(
        "{group}: {rounds} rounds x {iters} iterations in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    for (case, m) in cases.iter().zip(&medians) {
        let (lo, hi) = case
            .times
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(lo, hi), &t| {
                (lo.min(t), hi.max(t))
            });
        eprintln!(
            "  {:<28} median {:>9.2} ms  (min {:.2}, max {:.2})",
            case.name,
            m * 1e3,
            lo * 1e3,
            hi * 1e3
        );
    }
    medians
}

fn scalar(t: Tensor<1>) -> f32 {
    t.try_into_vec_as::<f32>().expect("f32 scalar")[0]
}

/// Waits for a tensor by reading one value of it back.
fn sync<const D: usize>(t: Tensor<D>) {
    let _ = scalar(t.sum());
}

/// One Stage III gradient, as `policy_stage::refine_grads` computes it: `L_act + lambda *
/// L_align` by PCGrad (two forward/backward passes) or by the backward of the plain sum.
fn refine_grads(
    net: &PolicyNet,
    batch: &TrainBatch,
    flow: &FlowSample,
    g_hat: Tensor<2>,
    align: &Alignment,
) -> BenchResult<GradientsParams> {
    let out = net.loss(&batch.obs, flow)?;
    let l_act = out.per_sample.mean();
    let l_align = alignment_loss(out.alpha, g_hat.clone())?
        .mean()
        .mul_scalar(align.lambda);
    let (_act, _align) = (scalar(l_act.clone()), scalar(l_align.clone()));
    if !align.pcgrad {
        return Ok(GradientsParams::from_grads(
            (l_act + l_align).backward(),
            net,
        ));
    }
    let g_act = GradientsParams::from_grads(l_act.backward(), net);
    drop(l_align);
    let again = net.loss(&batch.obs, flow)?;
    let l_align = alignment_loss(again.alpha, g_hat)?
        .mean()
        .mul_scalar(align.lambda);
    let g_align = GradientsParams::from_grads(l_align.backward(), net);
    let (grads, stats) = pcgrad(net, g_act, g_align);
    let _ = stats.cosine();
    Ok(grads)
}

/// Median seconds of the parts of one relevance estimate.
struct RelevanceParts {
    /// A clean forward pass (`net.loss`) timed in the same rotation, the unit of the parts.
    clean_forward: f64,
    clean_encode: f64,
    masked: f64,
    blur: f64,
    blurred_encode: f64,
    variants_loss: f64,
}

/// Times the parts of `relevance::estimate` separately (alternating), as it does them: the
/// clean tokens; `V` masked views encoded once each and spliced into the batch; the host blur of
/// `V * K` blocks per frame; their `V * K` encodes of `B` single views, spliced; one batched loss
/// over all `1 + V + V * K` variants.
fn relevance_parts(
    net: &PolicyNet,
    batch: &TrainBatch,
    images: &[MultiViewImage],
    flow: &FlowSample,
    spec: &InterventionSpec,
    rounds: usize,
    iters: usize,
) -> BenchResult<RelevanceParts> {
    let obs = &batch.obs;
    let b = images.len();
    let views = net.views();
    let [_, _, _, side, _] = obs.images.dims();
    let device = obs.images.device();
    let clean_tokens = net.encode_vision(obs.images.clone())?;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let sampled: Vec<Vec<Vec<usize>>> = (0..b)
        .map(|_| {
            (0..views)
                .map(|_| spec.candidates.sample(spec.k, &mut rng))
                .collect()
        })
        .collect::<Result<_, _>>()?;
    // (view, candidate slot) in the order `estimate` makes the variants.
    let slots: Vec<(usize, usize)> = (0..views)
        .flat_map(|v| (0..spec.k).map(move |k| (v, k)))
        .collect();
    let blur = || -> Vec<Tensor<5>> {
        slots
            .iter()
            .map(|&(v, k)| {
                let mut pixels = Vec::with_capacity(b * 3 * side * side);
                for (img, frame) in images.iter().zip(&sampled) {
                    let mut one =
                        MultiViewImage::from_vec(1, side, img.view(v).to_vec()).expect("one view");
                    let candidate = spec.candidates.as_slice()[frame[v][k]];
                    one.apply(&Intervention::BlurRegion {
                        view: 0,
                        candidate,
                        sigma: spec.sigma,
                    })
                    .expect("blur");
                    pixels.extend_from_slice(one.as_slice());
                }
                Tensor::<5>::from_data(TensorData::new(pixels, [b, 1, 3, side, side]), &device)
            })
            .collect()
    };
    let blurred = blur();
    let masked_tokens = || -> Vec<Tensor<3>> {
        (0..views)
            .map(|v| {
                let mut masked = MultiViewImage::zeros(1, side).expect("image");
                masked.mask_view(0, spec.fill).expect("mask");
                let pixels = Tensor::<5>::from_data(
                    TensorData::new(masked.into_vec(), [1, 1, 3, side, side]),
                    &device,
                );
                let t = net
                    .encode_views(pixels, &[v])
                    .expect("encode")
                    .repeat_dim(0, b);
                splice_view(clean_tokens.clone(), v, t).expect("splice")
            })
            .collect()
    };
    let blurred_tokens = || -> Vec<Tensor<3>> {
        slots
            .iter()
            .zip(&blurred)
            .map(|(&(v, _), pixels)| {
                let t = net.encode_views(pixels.clone(), &[v]).expect("encode");
                splice_view(clean_tokens.clone(), v, t).expect("splice")
            })
            .collect()
    };
    let mut variants = vec![clean_tokens.clone()];
    variants.extend(masked_tokens());
    variants.extend(blurred_tokens());
    let n = variants.len();
    let stacked = TokenObservation {
        vision_tokens: Tensor::cat(variants, 0),
        state: obs.state.clone().repeat_dim(0, n),
        language: obs.language.repeat_batch(n),
    };
    let flows = flow.repeat_batch(n);
    let m = alternate(
        "relevance parts",
        vec![
            Case::new("clean forward", || {
                sync(net.loss(obs, flow).expect("loss").per_sample);
            }),
            Case::new("clean encode_vision", || {
                sync(net.encode_vision(obs.images.clone()).expect("encode"));
            }),
            Case::new("masked views", || {
                for t in masked_tokens() {
                    sync(t);
                }
            }),
            Case::new("host blur", || {
                let _ = blur();
            }),
            Case::new("blurred views", || {
                for t in blurred_tokens() {
                    sync(t);
                }
            }),
            Case::new("variants loss", || {
                let out = net.loss_from_tokens(&stacked, &flows).expect("loss");
                sync(out.per_sample);
            }),
        ],
        rounds,
        iters,
    );
    Ok(RelevanceParts {
        clean_forward: m[0],
        clean_encode: m[1],
        masked: m[2],
        blur: m[3],
        blurred_encode: m[4],
        variants_loss: m[5],
    })
}

fn target_dir() -> PathBuf {
    std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../target"))
}

fn main() -> BenchResult<()> {
    let started = Instant::now();
    let rounds = env_usize("ACTGAZE_BENCH_ROUNDS", 5);
    let iters = env_usize("ACTGAZE_BENCH_ITERS", 2);
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let cfg = ExperimentConfig::load(&root.join("configs/quick.toml"))?;
    let batch_size = cfg.stage1.optim.batch_size;
    let nproc = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = rayon::current_num_threads();

    let t = Instant::now();
    let dataset = Dataset::generate(cfg.task, EPISODES, cfg.seed, &cfg.sim, cfg.data.norm)?;
    let data = DemoData::new(dataset, &cfg);
    eprintln!(
        "data: {EPISODES} episodes of {} ({} training frames) generated in {:.1} s",
        cfg.task,
        data.train_frames().len(),
        t.elapsed().as_secs_f64()
    );
    let net_cfg = PolicyNetConfig::from_experiment(
        &cfg,
        VIEWS,
        STATE_DIM,
        ACTION_DIM,
        data.tokenizer.vocab_size(),
    );
    let flops = net_cfg.flops();
    let side = cfg.sim.image_side;

    let device = Device::flex();
    let train_device = device.clone().autodiff();
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(0xBE4C));
    train_device.seed(cfg.seed);
    let init = net_cfg.init(&train_device)?;
    let params = init.num_params();
    // The frozen policy of Stages II and III (inference device, no autodiff).
    let frozen = init.valid();

    let frames = data.sample_train(batch_size, &mut rng);
    let images = data.images(&frames)?;
    let batch_train = data.batch(&frames, &train_device)?;
    let batch_inf = data.batch(&frames, &device)?;
    let flow_train = FlowSample::draw(batch_train.actions.clone(), &cfg.policy, &mut rng)?;
    let flow_inf = FlowSample::draw(batch_inf.actions.clone(), &cfg.policy, &mut rng)?;
    let spec = InterventionSpec::from_config(&cfg.gaze, side, data.mean_colour())?;
    let head_cfg =
        GazeHeadConfig::from_core(&cfg.gaze, cfg.vision.d_model, 2 * cfg.vision.d_model, VIEWS);

    // ---- Group 1: Stage I step, Stage II step, clean forward, data batch, large matmul. ----
    let o1 = &cfg.stage1.optim;
    let lr1 = learning_rate(o1.warmup_steps, o1);
    let mut net1 = init.clone();
    let mut optim1 = make_optimizer(o1);
    let stage1 = Case::new("stage1 step", || {
        let loss = net1
            .loss(&batch_train.obs, &flow_train)
            .expect("loss")
            .mean();
        let _ = scalar(loss.clone());
        let grads = GradientsParams::from_grads(loss.backward(), &net1);
        let (grads, _) = clip_global_norm(&net1, grads, o1.grad_clip);
        net1 = optim1.step(lr1, net1.clone(), grads);
    });

    let o2 = &cfg.stage2.optim;
    let lr2 = learning_rate(o2.warmup_steps, o2);
    let weight = cfg.gaze.camera_mass_weight;
    train_device.seed(cfg.seed.wrapping_add(20));
    let mut head = head_cfg.init(&train_device)?;
    let mut optim2 = make_optimizer(o2);
    let mut rng2 = ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(21));
    // (relevance estimate incl. context, gaze head forward/backward/step) seconds per step.
    let mut stage2_parts: Vec<(f64, f64)> = Vec::new();
    let stage2 = Case::new("stage2 step", || {
        let t0 = Instant::now();
        let flows = (0..spec.draws)
            .map(|_| FlowSample::draw(batch_inf.actions.clone(), &cfg.policy, &mut rng2))
            .collect::<Result<Vec<_>, _>>()
            .expect("flow");
        let relevance = estimate(&frozen, &batch_inf.obs, &images, &flows, &spec, &mut rng2)
            .expect("relevance");
        let prefix = frozen
            .prefix_from_tokens(&batch_inf.obs.with_tokens(relevance.clean_tokens.clone()))
            .expect("prefix");
        let rb = RelevanceBatch {
            relevance,
            context: prefix.context(),
        };
        sync(rb.context.clone());
        let t1 = Instant::now();
        let out = gaze_loss(&head, &spec, &rb, weight).expect("gaze loss");
        let _ = scalar(out.loss.clone());
        let grads = GradientsParams::from_grads(out.loss.backward(), &head);
        let (grads, _) = clip_global_norm(&head, grads, o2.grad_clip);
        head = optim2.step(lr2, head.clone(), grads);
        let t2 = Instant::now();
        stage2_parts.push(((t1 - t0).as_secs_f64(), (t2 - t1).as_secs_f64()));
    });

    let clean = Case::new("clean forward", || {
        let out = frozen.loss(&batch_inf.obs, &flow_inf).expect("loss");
        sync(out.per_sample);
    });

    let mut rng_b = ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_add(3));
    let data_batch = Case::new("data batch", || {
        let f = data.sample_train(batch_size, &mut rng_b);
        let b = data.batch(&f, &device).expect("batch");
        sync(b.actions);
    });

    let a = Tensor::<2>::random([MATMUL_N, MATMUL_N], Distribution::Default, &device);
    let b = Tensor::<2>::random([MATMUL_N, MATMUL_N], Distribution::Default, &device);
    let matmul = Case::new("matmul 1024^3", || {
        sync(a.clone().matmul(b.clone()));
    });

    let g1 = alternate(
        "stages I/II",
        vec![stage1, stage2, clean, data_batch, matmul],
        rounds,
        iters,
    );
    let [s1, s2, fwd, batch_ms, mm] = [g1[0], g1[1], g1[2], g1[3], g1[4]];
    // The warm-up iteration is the first entry; medians over the measured ones.
    let measured = &stage2_parts[1.min(stage2_parts.len())..];
    let rel = median(&measured.iter().map(|p| p.0).collect::<Vec<_>>());
    let head_s = median(&measured.iter().map(|p| p.1).collect::<Vec<_>>());

    // ---- Group 2: where the relevance estimate's time goes (its parts, from public pieces). ----
    let parts = relevance_parts(
        &frozen, &batch_inf, &images, &flow_inf, &spec, rounds, iters,
    )?;

    // ---- Group 3: Stage III with PCGrad against without. ----
    let o3 = &cfg.stage3.optim;
    let lr3 = learning_rate(o3.warmup_steps, o3);
    device.seed(cfg.seed.wrapping_add(30));
    let frozen_head: GazeHead = head_cfg.init(&device)?;
    let with = Alignment {
        head: frozen_head.clone(),
        frozen: frozen.clone(),
        lambda: cfg.stage3.lambda_align,
        pcgrad: true,
    };
    let without = Alignment {
        head: frozen_head,
        frozen: frozen.clone(),
        lambda: cfg.stage3.lambda_align,
        pcgrad: false,
    };
    let (mut net_a, mut net_b) = (init.clone(), init.clone());
    let (mut optim_a, mut optim_b) = (make_optimizer(o3), make_optimizer(o3));
    let step3 = |net: &mut PolicyNet, optim: &mut burn::optim::ModuleOptimizer, al: &Alignment| {
        let g_hat = al.g_hat(&batch_train.obs, &train_device).expect("g_hat");
        let grads = refine_grads(net, &batch_train, &flow_train, g_hat, al).expect("grads");
        let (grads, _) = clip_global_norm(&*net, grads, o3.grad_clip);
        *net = optim.step(lr3, net.clone(), grads);
    };
    let pc = Case::new("stage3 step, PCGrad", || {
        step3(&mut net_a, &mut optim_a, &with)
    });
    let plain = Case::new("stage3 step, plain sum", || {
        step3(&mut net_b, &mut optim_b, &without)
    });
    let g3 = alternate("stage III", vec![pc, plain], rounds, iters);
    let (s3_pc, s3_plain) = (g3[0], g3[1]);

    // ---- Group 4: inference, batch 1 cached / uncached, batch 50 cached. ----
    let policy = net1.valid();
    let one = data.batch(&data.sample_train(1, &mut rng), &device)?;
    let many = data.batch(&data.sample_train(BIG_BATCH, &mut rng), &device)?;
    let noise = |b: usize| {
        Tensor::<3>::random(
            [b, cfg.policy.chunk, ACTION_DIM],
            Distribution::Normal(0.0, 1.0),
            &device,
        )
    };
    let (noise1, noise50) = (noise(1), noise(BIG_BATCH));
    let cached1 = Case::new("sample, batch 1", || {
        let out = policy.sample(&one.obs, noise1.clone()).expect("sample");
        sync(out.actions);
    });
    let uncached1 = Case::new("sample_uncached, batch 1", || {
        let out = policy
            .sample_uncached(&one.obs, noise1.clone())
            .expect("sample");
        sync(out.actions);
    });
    let cached50 = Case::new("sample, batch 50", || {
        let out = policy.sample(&many.obs, noise50.clone()).expect("sample");
        sync(out.actions);
    });
    let gi = alternate(
        "inference",
        vec![cached1, uncached1, cached50],
        rounds,
        iters + 1,
    );
    let (inf1, inf1_unc, inf50) = (gi[0], gi[1], gi[2]);

    // ---- Report. ----
    let b = batch_size as f64;
    let train_gflop = flops.train_step as f64 * b / 1e9;
    let achieved = train_gflop / s1;
    let matmul_gflops = 2.0 * (MATMUL_N as f64).powi(3) / mm / 1e9;
    let ms = |s: f64| s * 1e3;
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
    let row = |name: &str, s: f64, ratio: Option<(f64, &str)>| match ratio {
        Some((r, of)) => println!("{name:<46} {:>10.1} {r:>9.2}x  {of}", ms(s)),
        None => println!("{name:<46} {:>10.1}", ms(s)),
    };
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
    row("Stage II step", s2, Some((s2 / fwd, "of clean forward")));
    row("", s2, Some((s2 / s1, "of Stage I step")));
    row(
        "  relevance estimate (+context)",
        rel,
        Some((rel / fwd, "of clean forward")),
    );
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
        "  gaze head fwd+bwd+step",
        head_s,
        Some((head_s / s2, "of Stage II step")),
    );
    row("data batch (sample + decode + upload)", batch_ms, None);
    row("Stage III step, plain sum", s3_plain, None);
    row(
        "Stage III step, PCGrad",
        s3_pc,
        Some((s3_pc / s3_plain, "of plain sum")),
    );
    row("", s3_pc, Some((s3_pc / s1, "of Stage I step")));
    row(
        &format!(
            "inference chunk, batch 1, {} steps, cached",
            cfg.policy.inference_steps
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

    let report = json!({
        "bench": "actgaze-train/stages",
        "preset": cfg.name,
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
            "clean_forward": ms(fwd),
            "data_batch": ms(batch_ms),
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
            },
        },
        "wall_s": started.elapsed().as_secs_f64(),
    });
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
