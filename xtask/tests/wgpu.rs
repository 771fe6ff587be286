//! burn's wgpu backend against burn-flex: the same weights and inputs on both devices give the
//! same numbers within f32 rounding, for every computation a run makes (the ViT, the action
//! expert and its attention `alpha`, a Stage I loss and its gradients, one frame's
//! counterfactual relevance, the gaze loss and its gradients, a Stage III gradient with PCGrad),
//! and the smoke preset trains and evaluates end to end on wgpu.
//!
//! Built only with `--features wgpu` (`required-features`). Without a GPU, Mesa's llvmpipe is a
//! conformant Vulkan device on the CPU (`apt-get install mesa-vulkan-drivers libvulkan1`); a
//! machine where wgpu finds no adapter at all fails here with a message saying what to install.
//!
//! Tolerances: both backends compute in f32 and differ only in the order of their reductions
//! (matmul tiling, the softmax and LayerNorm row sums, the fused CPU kernels against burn's
//! decomposed ops on wgpu). A sum of n terms in another order differs by about
//! `sqrt(n) * 6e-8` relative; a few layers of 16- to 512-term sums give 1e-6 to 1e-5, so values
//! are compared at [`VALUES`] relative to their tensor's largest magnitude (measured on
//! llvmpipe: 1e-7 to 5e-7). A weight's gradient is a sum over the batch and the 512 tokens of
//! terms that largely cancel (a softmax's logit gradients sum to zero), so its relative error
//! is eps * sqrt(n) times the terms' size over the sum's: measured 5e-7 to 1.05e-3 (relative
//! L2 error per parameter), compared at [`GRADS`]. Relevance responses are differences of two
//! nearly equal losses, so their error is the losses' rounding, about 1e-6 of the clean loss
//! whatever their own size (measured: 2.4e-7 on a clean loss of 1.87), compared at [`VALUES`]
//! of the clean loss.

use std::path::Path;
use std::sync::OnceLock;

use actgaze_core::Normalizer;
use actgaze_core::config::GazeConfig;
use actgaze_gaze::GazeHeadConfig;
use actgaze_policy::{FlowSample, PolicyNet, PolicyNetConfig};
use actgaze_train::relevance::{InterventionSpec, estimate};
use actgaze_train::stage2::{RelevanceBatch, gaze_loss_on, gaze_targets};
use actgaze_train::stage3::refine_grads;
use actgaze_vision::{init_seeded, to_vec};
use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

mod common;
/// The policy tests' configuration and synthetic frames: two 32-px views, a 3-wide state, a
/// 2-wide action, chunks of 4.
#[path = "../../actgaze-policy/tests/common/mod.rs"]
mod policy;
use policy::{ACTION, Frames, SIDE, STATE, VIEWS, flow, tokenizer};

/// Largest difference of a value, relative to its tensor's largest magnitude.
const VALUES: f32 = 1e-4;
/// Relative difference of a smoke run's losses on wgpu and flex, at any step (see
/// [`smoke_preset_trains_on_wgpu_as_on_flex`]).
const LOSSES: f64 = 1e-3;
/// Relative L2 error of a parameter's gradient (see the module docs).
const GRADS: f64 = 5e-3;

const BATCH: usize = 3;

/// The wgpu device, initialized once for the process.
fn wgpu() -> Device {
    static DEVICE: OnceLock<Device> = OnceLock::new();
    DEVICE
        .get_or_init(|| {
            Device::wgpu_options().init().unwrap_or_else(|e| {
                panic!(
                    "no wgpu adapter could be initialized ({e}). These tests need a Vulkan \
                     device: a GPU driver, or without a GPU Mesa's llvmpipe on the CPU \
                     (Debian/Ubuntu: apt-get install mesa-vulkan-drivers libvulkan1)"
                )
            })
        })
        .clone()
}

/// The policy tests' tiny network with a second ViT layer: a two-layer ViT, a two-layer action
/// expert with no prefix layers (so relevance takes the spliced-keys path, as the presets' does),
/// two heads.
fn net_config() -> PolicyNetConfig {
    let mut cfg = policy::config(0);
    cfg.vision.layers = 2;
    cfg
}

/// The same initial weights on `device` as on the CPU (drawn on burn-flex, then moved).
fn net_on(device: &Device) -> PolicyNet {
    init_seeded(device, 7, |host| net_config().init(host)).expect("valid config")
}

/// Largest `|a - b|` relative to `b`'s largest magnitude (at least `1e-12`).
fn rel_max(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    let scale = b.iter().fold(1e-12f32, |m, v| m.max(v.abs()));
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
        / scale
}

fn assert_close<const D: usize>(what: &str, wgpu: Tensor<D>, flex: Tensor<D>) {
    assert_eq!(wgpu.dims(), flex.dims(), "{what}: shapes");
    let (a, b) = (to_vec(wgpu), to_vec(flex));
    assert!(
        a.iter().all(|v| v.is_finite()),
        "{what}: non-finite on wgpu"
    );
    let d = rel_max(&a, &b);
    eprintln!("{what}: largest relative difference {d:e}");
    assert!(
        d <= VALUES,
        "{what}: wgpu differs from flex by {d:e} (bound {VALUES:e})"
    );
}

/// Every float parameter's gradient, in visiting order (none where the loss does not reach).
struct Collect<'a> {
    grads: &'a GradientsParams,
    out: Vec<Vec<f32>>,
}

impl ModuleVisitor for Collect<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            self.out.push(to_vec(g));
        }
    }
}

fn collect<M: Module>(module: &M, grads: &GradientsParams) -> Vec<Vec<f32>> {
    let mut v = Collect { grads, out: vec![] };
    module.visit(&mut v);
    v.out
}

/// Compares two models' gradients parameter by parameter, in the order the modules visit them
/// (the two models are built alike, so their parameters come in the same order).
fn assert_grads_close<M: Module>(
    what: &str,
    wgpu_model: &M,
    wgpu_grads: &GradientsParams,
    flex_model: &M,
    flex_grads: &GradientsParams,
) {
    let a = collect(wgpu_model, wgpu_grads);
    let b = collect(flex_model, flex_grads);
    assert_eq!(a.len(), b.len(), "{what}: parameters with a gradient");
    assert!(!b.is_empty(), "{what}: no gradient at all");
    let sq = |v: &[f32]| v.iter().map(|y| f64::from(*y).powi(2)).sum::<f64>();
    let global = b.iter().map(|g| sq(g)).sum::<f64>().sqrt();
    assert!(global > 0.0, "{what}: the loss reaches no parameter");
    // A parameter's error relative to its own gradient, or to a thousandth of the whole
    // gradient where its own is smaller (a gradient that is zero in exact arithmetic, such as a
    // softmax logit's shared bias, is rounding noise on both backends).
    let mut worst = 0.0f64;
    for (ga, gb) in a.iter().zip(&b) {
        assert_eq!(ga.len(), gb.len(), "{what}: parameter order");
        let diff: Vec<f32> = ga.iter().zip(gb).map(|(x, y)| x - y).collect();
        let floor = (sq(gb).sqrt()).max(1e-3 * global);
        worst = worst.max(sq(&diff).sqrt() / floor);
    }
    eprintln!(
        "{what}: {} gradients, largest relative L2 error {worst:e}",
        b.len()
    );
    assert!(
        worst <= GRADS,
        "{what}: gradients differ by {worst:e} (bound {GRADS:e})"
    );
}

#[test]
fn vit_forward_matches_flex() {
    let (flex, gpu) = (Device::flex(), wgpu());
    let frames = Frames::random(BATCH, 1);
    let run = |device: &Device| {
        net_on(device)
            .encode_vision(frames.observation(device).images)
            .expect("encode")
    };
    assert_close("ViT tokens", run(&gpu), run(&flex));
}

#[test]
fn expert_forward_and_alpha_match_flex() {
    let (flex, gpu) = (Device::flex(), wgpu());
    let frames = Frames::random(BATCH, 2);
    let run = |device: &Device| {
        net_on(device)
            .loss(&frames.observation(device), &flow(BATCH, 3, device))
            .expect("loss")
    };
    let (a, b) = (run(&gpu), run(&flex));
    assert_close("velocity", a.velocity, b.velocity);
    assert_close("alpha", a.alpha, b.alpha);
    assert_close("per-sample L_act", a.per_sample, b.per_sample);
}

#[test]
fn stage1_loss_and_gradients_match_flex() {
    let (flex, gpu) = (Device::flex().autodiff(), wgpu().autodiff());
    let frames = Frames::random(BATCH, 4);
    let run = |device: &Device| {
        let net = net_on(device);
        let loss = net
            .loss(&frames.observation(device), &flow(BATCH, 5, device))
            .expect("loss")
            .mean();
        let value = to_vec(loss.clone())[0];
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        (net, value, grads)
    };
    let (net_w, loss_w, grads_w) = run(&gpu);
    let (net_f, loss_f, grads_f) = run(&flex);
    assert_close(
        "Stage I loss",
        Tensor::<1>::from_floats([loss_w], &flex),
        Tensor::<1>::from_floats([loss_f], &flex),
    );
    assert_grads_close("Stage I", &net_w, &grads_w, &net_f, &grads_f);
}

fn spec() -> InterventionSpec {
    let gaze = GazeConfig {
        k: 4,
        draws: 2,
        ..GazeConfig::default()
    };
    InterventionSpec::from_config(&gaze, SIDE, [0.5; 3]).expect("valid spec")
}

/// One relevance batch on `device`: the estimate's candidates are drawn from the same seed.
fn relevance(frames: &Frames, device: &Device) -> RelevanceBatch {
    let net = net_on(device);
    let obs = frames.observation(device);
    let spec = spec();
    let b = frames.images.len();
    let flows: Vec<FlowSample> = (0..spec.draws)
        .map(|m| flow(b, 10 + m as u64, device))
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let relevance =
        estimate(&net, &obs, &frames.images, &flows, &spec, &mut rng).expect("estimate");
    let context = net
        .prefix_from_tokens(&obs.with_tokens(relevance.clean_tokens.clone()))
        .expect("prefix")
        .context();
    RelevanceBatch { relevance, context }
}

#[test]
fn relevance_of_one_frame_matches_flex() {
    let (flex, gpu) = (Device::flex(), wgpu());
    let frames = Frames::random(1, 6);
    let (a, b) = (
        relevance(&frames, &gpu).relevance,
        relevance(&frames, &flex).relevance,
    );
    assert_eq!(a.sampled, b.sampled, "the same candidates are drawn");
    let clean = b.clean_loss[0];
    assert!(
        (a.clean_loss[0] - clean).abs() <= VALUES * clean.abs(),
        "clean loss {} vs {clean}",
        a.clean_loss[0]
    );
    // Responses are loss differences: their rounding is the losses' (see the module docs).
    let tol = VALUES * clean.abs();
    let responses = |r: &actgaze_train::relevance::Relevance| -> Vec<f32> {
        r.r_view[0]
            .iter()
            .chain(r.r_block[0].iter().flatten())
            .copied()
            .collect()
    };
    let (ra, rb) = (responses(&a), responses(&b));
    let worst = ra
        .iter()
        .zip(&rb)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    eprintln!(
        "relevance: clean loss {clean}, {} responses, largest difference {worst:e} (bound {tol:e})",
        rb.len()
    );
    assert!(
        rb.iter().any(|r| r.abs() > 10.0 * tol),
        "the interventions change the loss"
    );
    assert!(worst <= tol, "responses differ by {worst:e}");
}

/// `module` with every weight replaced by a draw of `N(0, 0.3^2)` (a fresh gaze head's output
/// layer is zero, which would leave most gradients zero).
fn randomized<M: Module>(module: M, seed: u64) -> M {
    struct Fill(ChaCha8Rng);
    impl burn::module::ModuleMapper for Fill {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let rng = &mut self.0;
            param.map(|t| {
                let tracked = t.is_require_grad();
                let shape = t.shape();
                let values: Vec<f32> = (0..shape.num_elements())
                    .map(|_| 0.3 * (rng.random::<f32>() * 2.0 - 1.0) * 1.7)
                    .collect();
                let fresh = Tensor::<D>::from_data(TensorData::new(values, shape), &t.device());
                if tracked { fresh.require_grad() } else { fresh }
            })
        }
    }
    module.map(&mut Fill(ChaCha8Rng::seed_from_u64(seed)))
}

#[test]
fn gaze_loss_and_gradients_match_flex() {
    let (flex, gpu) = (Device::flex(), wgpu());
    let frames = Frames::random(BATCH, 7);
    let spec = spec();
    // The targets from the CPU's estimate, so both heads learn from the same q and w.
    let batch_f = relevance(&frames, &flex);
    let targets = gaze_targets(&batch_f.relevance, &spec).expect("targets");
    let batch_w = RelevanceBatch {
        relevance: actgaze_train::relevance::Relevance {
            clean_tokens: batch_f.relevance.clean_tokens.clone().to_device(&gpu),
            ..batch_f.relevance.clone()
        },
        context: batch_f.context.clone().to_device(&gpu),
    };
    let run = |batch: &RelevanceBatch, device: &Device| {
        let train = device.clone().autodiff();
        let cfg = GazeHeadConfig::from_core(&GazeConfig::default(), 16, 32, VIEWS);
        let head =
            init_seeded(&train, 8, |host| cfg.init(host).map(|h| randomized(h, 8))).expect("head");
        let out = gaze_loss_on(&head, &spec, batch, &targets, 1.0).expect("gaze loss");
        let value = to_vec(out.loss.clone())[0];
        let grads = GradientsParams::from_grads(out.loss.backward(), &head);
        (head, value, grads)
    };
    let (head_w, loss_w, grads_w) = run(&batch_w, &gpu);
    let (head_f, loss_f, grads_f) = run(&batch_f, &flex);
    assert_close(
        "gaze loss",
        Tensor::<1>::from_floats([loss_w], &flex),
        Tensor::<1>::from_floats([loss_f], &flex),
    );
    assert_grads_close("gaze head", &head_w, &grads_w, &head_f, &grads_f);
}

#[test]
fn stage3_pcgrad_step_matches_flex() {
    let (flex, gpu) = (Device::flex().autodiff(), wgpu().autodiff());
    let frames = Frames::random(BATCH, 9);
    // A gaze map: a distribution over each frame's patches.
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let n = VIEWS * 256;
    let mut g: Vec<f32> = (0..BATCH * n)
        .map(|_| rng.random::<f32>().powi(4))
        .collect();
    for row in g.chunks_mut(n) {
        let s: f32 = row.iter().sum();
        row.iter_mut().for_each(|v| *v /= s);
    }
    let run = |device: &Device| {
        let net = net_on(device);
        let g_hat = Tensor::<2>::from_data(TensorData::new(g.clone(), [BATCH, n]), device);
        // lambda large enough that the alignment term's gradient conflicts and PCGrad projects.
        let step = refine_grads(
            &net,
            &frames.observation(device),
            &flow(BATCH, 13, device),
            g_hat,
            1e3,
            true,
            1,
        )
        .expect("refine");
        (net, step)
    };
    let (net_w, a) = run(&gpu);
    let (net_f, b) = run(&flex);
    eprintln!(
        "Stage III: L_act {} / {}, lambda L_align {} / {}, cosine {:?} / {:?}",
        a.act, b.act, a.align, b.align, a.cosine, b.cosine
    );
    assert!((a.act - b.act).abs() <= VALUES * b.act.abs(), "L_act");
    assert!(
        (a.align - b.align).abs() <= VALUES * b.align.abs(),
        "L_align"
    );
    let (ca, cb) = (a.cosine.expect("pcgrad"), b.cosine.expect("pcgrad"));
    assert!((ca - cb).abs() <= 1e-3, "cosine {ca} vs {cb}");
    assert_grads_close("Stage III (PCGrad)", &net_w, &a.grads, &net_f, &b.grads);
}

/// A checkpoint written from wgpu holds the same bytes as one written from the CPU with the
/// same weights, and loads on either device with the same forward.
#[test]
fn checkpoints_move_between_wgpu_and_flex() {
    let (flex, gpu) = (Device::flex(), wgpu());
    let dir = common::scratch("wgpu-ckpt");
    let contents = actgaze_policy::CheckpointContents {
        config: net_config(),
        tokenizer: tokenizer(),
        norm: actgaze_core::NormStats {
            state: Normalizer::identity(STATE),
            action: Normalizer::identity(ACTION),
        },
        extra: Default::default(),
    };
    let save = |device: &Device, name: &str| {
        let (w, m) = (
            dir.join(format!("{name}.safetensors")),
            dir.join(format!("{name}.json")),
        );
        actgaze_policy::save_checkpoint(&net_on(device), &contents, &w, &m).expect("save");
        (w, m)
    };
    let (gpu_w, gpu_m) = save(&gpu, "wgpu");
    let (cpu_w, _) = save(&flex, "flex");
    assert_eq!(
        std::fs::read(&gpu_w).expect("weights"),
        std::fs::read(&cpu_w).expect("weights"),
        "the same bytes from either device"
    );
    let frames = Frames::random(BATCH, 14);
    let tokens = |device: &Device| {
        let (net, _) = actgaze_policy::load_checkpoint(&gpu_w, &gpu_m, device).expect("load");
        net.encode_vision(frames.observation(device).images)
            .expect("encode")
    };
    assert_close("tokens of a wgpu checkpoint", tokens(&gpu), tokens(&flex));
    let _ = std::fs::remove_dir_all(&dir);
}

// --- The smoke preset end to end on wgpu ---

fn train(backend: &str, config: &Path, out: &Path) {
    let (output, text) = common::output(
        common::xtask()
            .args(["train", "--backend", backend, "--config"])
            .arg(config)
            .arg("--out")
            .arg(out),
    );
    assert!(
        output.status.success(),
        "train --backend {backend} failed:\n{text}"
    );
}

fn report(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("report.json")).expect("report.json written");
    serde_json::from_str(&text).expect("report.json parses")
}

/// The smoke preset, `cargo xtask-gpu train --config configs/smoke.toml --backend wgpu`, writes
/// the same report files as on flex, from the same initial weights (drawn on the CPU for every
/// backend, `actgaze_vision::to_run_device`). Every stage's losses agree step by step: the first
/// to rounding ([`VALUES`]), every later one within [`LOSSES`], as Adam compounds the rounding
/// over the steps (measured on llvmpipe: 1e-5 at most over the 26 losses). The smoke model
/// learns next to nothing in its few steps (its S_GT values sit at chance and it succeeds in
/// no episode), so the report's S_GT is compared to 0.02 and its success counts to 2 of the 4
/// episodes: closed-loop control amplifies any difference in an action through every later
/// frame.
#[test]
fn smoke_preset_trains_on_wgpu_as_on_flex() {
    let scratch = common::scratch("wgpu");
    let config = common::smoke_config(&scratch);
    let (flex_run, wgpu_run) = (scratch.join("flex"), scratch.join("wgpu"));
    train("cpu", &config, &flex_run);
    train("wgpu", &config, &wgpu_run);
    let files = |dir: &Path| -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(dir)
            .expect("run directory")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .filter(|n| !n.ends_with(".lock"))
            .collect();
        names.sort();
        names
    };
    assert_eq!(files(&wgpu_run), files(&flex_run), "the same outputs");
    // Every stage's training and validation losses, step by step.
    let losses = |dir: &Path| -> Vec<(String, i64, f64)> {
        std::fs::read_to_string(dir.join("metrics.jsonl"))
            .expect("metrics.jsonl")
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("a metric line"))
            .flat_map(|v| {
                let stage = v["stage"].as_str().unwrap_or_default().to_string();
                let step = v["step"].as_i64().unwrap_or_default();
                ["loss", "val_loss"]
                    .into_iter()
                    .filter_map(|k| v[k].as_f64().map(|x| (format!("{stage} {k}"), step, x)))
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    let (lw, lf) = (losses(&wgpu_run), losses(&flex_run));
    assert_eq!(lw.len(), lf.len(), "the same metric lines");
    let mut worst = (0.0f64, String::new());
    for ((name, step, a), (name_f, step_f, b)) in lw.iter().zip(&lf) {
        assert_eq!((name, step), (name_f, step_f), "the same metric lines");
        let d = (a - b).abs() / b.abs();
        if *step == 1 && name == "stage1 loss" {
            // The first step: the same weights and batch, only rounding differs.
            assert!(
                d <= f64::from(VALUES),
                "Stage I's first loss: wgpu {a}, flex {b}"
            );
        }
        if d > worst.0 {
            worst = (d, format!("{name} at step {step}: wgpu {a}, flex {b}"));
        }
    }
    eprintln!(
        "{} losses, largest relative difference {:e} ({})",
        lf.len(),
        worst.0,
        worst.1
    );
    assert!(
        worst.0 <= LOSSES,
        "losses differ by {:e}: {}",
        worst.0,
        worst.1
    );
    let (f, w) = (report(&flex_run), report(&wgpu_run));
    assert_eq!(w["backend"], "wgpu", "the report names its backend");
    for key in ["base_attention", "gaze_head", "refined_attention", "chance"] {
        let (a, b) = (&w["s_gt"][key], &f["s_gt"][key]);
        let (a, b) = (a.as_f64().expect(key), b.as_f64().expect(key));
        eprintln!("S_GT {key}: wgpu {a:.4}, flex {b:.4}");
        assert!(
            (a - b).abs() <= 0.02,
            "S_GT {key}: wgpu {a} against flex {b}"
        );
    }
    for method in ["base", "actgaze"] {
        let n = |r: &serde_json::Value| r["success"][method]["successes"].as_i64().expect(method);
        let (a, b) = (n(&w), n(&f));
        eprintln!("success {method}: wgpu {a}, flex {b}");
        assert!(
            (a - b).abs() <= 2,
            "{method} successes: wgpu {a} against flex {b}"
        );
    }
    let _ = std::fs::remove_dir_all(&scratch);
}
