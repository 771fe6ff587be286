//! Training parity with LeRobot 0.4.4: one training step of a checkpoint LeRobot trained
//! (`CKPT`, a `pretrained_model/`) on the batch, noise and results LeRobot wrote
//! (`FILE`, from `bench/lerobot_act_peer.py loss`: dropout at 0, `eps` fixed). Runs the
//! training forward (the VAE encoder's posterior, the reparametrized latent), LeRobot's loss,
//! backward on burn's autodiff backend, the global gradient clip and AdamW at LeRobot's preset,
//! and prints the differences: the posterior, the chunk and the losses relative to LeRobot's
//! magnitude, the gradient norm, every gradient relative to its tensor's largest, and the
//! updated weights relative to the largest change LeRobot's step made.
//!
//! Fails beyond [`LOSS_TOLERANCE`] (losses, posterior, chunk, gradient norm),
//! [`GRAD_TOLERANCE`] (each gradient tensor), [`OPTIMIZER_TOLERANCE`] (our AdamW step from
//! LeRobot's gradients) or [`STEP_TOLERANCE`] (the updated weights from ours).
//!
//! `cargo run --release -p actgaze-act --example train_parity -- CKPT FILE`

use std::collections::BTreeMap;
use std::path::Path;

use actgaze_act::train::{ActLoss, ActParams, AdamW, Grads, TrainBatch, act_loss, grad_norm};
use actgaze_act::transformer::sinusoidal_1d;
use actgaze_act::weights::StateDict;
use actgaze_act::{ActConfig, ActPolicy};
use burn::tensor::{Device, Tensor, TensorData};
use safetensors::SafeTensors;

type Fail = Box<dyn std::error::Error>;

/// Largest accepted relative difference of the losses, `mu`, `log_sigma_x2`, the chunk and the
/// gradient norm (measured 2026-12-24: see CHANGELOG).
const LOSS_TOLERANCE: f32 = 1e-4;
/// Largest accepted difference of a gradient tensor relative to its largest LeRobot magnitude
/// (floored at 1e-6 of the largest gradient of all tensors).
const GRAD_TOLERANCE: f32 = 1e-3;
/// Largest accepted difference of the weights our AdamW step gives from LeRobot's gradients,
/// beyond one ulp of the weight (the f32 rounding of the weight itself: a step of 1e-5 on a
/// weight of 0.3 is 300 of its ulps), relative to the largest change LeRobot's step made to any
/// weight (about the learning rate).
const OPTIMIZER_TOLERANCE: f32 = 1e-5;
/// The same for the whole step (our gradients), over the values whose gradients agree within
/// 10 %: AdamW's first step is about `lr * g / (|g| + 1e-8)`, so a gradient near 1e-8 that
/// differs in its last digits moves the weight by a visible fraction of `lr`.
const STEP_TOLERANCE: f32 = 1e-2;

struct Raw {
    shape: Vec<usize>,
    data: Vec<f32>,
}

fn raw(st: &SafeTensors, key: &str) -> Result<Raw, Fail> {
    let view = st.tensor(key).map_err(|e| format!("{key}: {e}"))?;
    let data = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok(Raw {
        shape: view.shape().to_vec(),
        data,
    })
}

fn tensor<const D: usize>(st: &SafeTensors, key: &str, device: &Device) -> Result<Tensor<D>, Fail> {
    let r = raw(st, key)?;
    let shape: [usize; D] = r
        .shape
        .try_into()
        .map_err(|_| format!("{key}: not of rank {D}"))?;
    Ok(Tensor::from_data(TensorData::new(r.data, shape), device))
}

fn values<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>, Fail> {
    Ok(t.inner()
        .into_data()
        .try_into_vec::<f32>()
        .map_err(|e| format!("{e:?}"))?)
}

/// max |a - b| and the largest |b|.
fn max_diff(a: &[f32], b: &[f32]) -> (f32, f32) {
    let d = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    (d, b.iter().map(|y| y.abs()).fold(0f32, f32::max))
}

/// The distance of two f32 in units in the last place (`u32::MAX` across signs but for zeros).
fn ulps(a: f32, b: f32) -> u32 {
    let key = |x: f32| {
        let bits = i64::from(x.to_bits() & 0x7fff_ffff);
        if x.is_sign_negative() { -bits } else { bits }
    };
    u32::try_from((key(a) - key(b)).unsigned_abs()).unwrap_or(u32::MAX)
}

/// Prints and returns max |ours - theirs| / max |theirs|.
fn report(what: &str, ours: &[f32], theirs: &[f32]) -> Result<f32, Fail> {
    if ours.len() != theirs.len() {
        return Err(format!("{what}: {} values vs {}", ours.len(), theirs.len()).into());
    }
    let (d, scale) = max_diff(ours, theirs);
    let rel = d / scale.max(f32::MIN_POSITIVE);
    println!("{what:<44} max abs diff {d:.3e}   relative {rel:.3e}   (max |LeRobot| {scale:.3e})");
    Ok(rel)
}

type Values = BTreeMap<String, Vec<f32>>;

/// The normalized batch and the noise LeRobot used, on `device`.
fn batch_of(
    config: &ActConfig,
    st: &SafeTensors,
    device: &Device,
) -> Result<(TrainBatch, Tensor<2>), Fail> {
    let images = config
        .cameras()
        .iter()
        .map(|(name, _)| tensor::<4>(st, &format!("batch.{name}"), device))
        .collect::<Result<Vec<_>, _>>()?;
    let state = match config.state() {
        Some((name, _)) => Some(tensor::<2>(st, &format!("batch.{name}"), device)?),
        None => None,
    };
    let pad = tensor::<2>(st, "batch.action_is_pad", device)?.greater_elem(0.5);
    let batch = TrainBatch {
        images,
        state,
        env_state: None,
        actions: tensor::<3>(st, "batch.action", device)?,
        action_is_pad: Some(pad),
    };
    let eps = tensor::<2>(st, "batch.eps", device)?;

    Ok((batch, eps))
}

/// The posterior, the chunk and the losses; returns the worst relative difference.
fn check_forward(loss: &ActLoss, st: &SafeTensors) -> Result<f32, Fail> {
    let mut worst_loss = 0f32;
    let out = &loss.output;
    let mu = out.mu.clone().ok_or("the checkpoint has no VAE")?;
    let lv = out
        .log_sigma_x2
        .clone()
        .ok_or("the checkpoint has no VAE")?;
    for (what, ours, key) in [
        ("mu", values(mu)?, "mu"),
        ("log_sigma_x2", values(lv)?, "log_sigma_x2"),
        (
            "chunk (normalized)",
            values(out.trace.actions.clone())?,
            "chunk",
        ),
        ("l1", values(loss.l1.clone())?, "l1"),
        ("kld", values(loss.kld.clone().ok_or("no kld")?)?, "kld"),
        ("total", values(loss.total.clone())?, "total"),
    ] {
        worst_loss = worst_loss.max(report(what, &ours, &raw(st, key)?.data)?);
    }

    Ok(worst_loss)
}

/// Every gradient; returns the worst relative difference and its tensor.
fn check_grads(params: &ActParams, grads: &Grads, st: &SafeTensors) -> Result<(f32, String), Fail> {
    // A gradient is compared relative to its tensor's largest LeRobot magnitude, floored at
    // 1e-6 of the largest of all tensors: the first decoder layer's self-attention works on
    // zero queries (`decoder_in` is zeros), so its q/k/v weights' gradients are zero but for
    // float noise (1e-11 against gradients of 1e1), and noise is only compared to that floor.
    let mut global_scale = 0f32;
    for key in grads.keys() {
        let t = raw(st, &format!("grad.{key}"))?;
        global_scale = global_scale.max(t.data.iter().map(|v| v.abs()).fold(0f32, f32::max));
    }
    let floor = 1e-6 * global_scale;
    let mut worst_grad = (0f32, String::new());
    let mut missing = Vec::new();
    let mut per_tensor = Vec::new();
    for (key, _) in params.shapes.iter() {
        let theirs = raw(st, &format!("grad.{key}")).ok();
        match (grads.get(key), theirs) {
            (Some(g), Some(t)) => {
                let ours = values(g.clone())?;
                let (d, scale) = max_diff(&ours, &t.data);
                let ours_scale = ours.iter().map(|v| v.abs()).fold(0f32, f32::max);
                let rel = d / scale.max(floor).max(f32::MIN_POSITIVE);
                per_tensor.push((rel, key.clone(), d, scale, ours_scale));
                if rel > worst_grad.0 {
                    worst_grad = (rel, key.clone());
                }
            }
            (None, None) => {}
            (ours, theirs) => missing.push(format!(
                "{key}: ours {}, LeRobot's {}",
                ours.is_some(),
                theirs.is_some()
            )),
        }
    }
    per_tensor.sort_by(|a, b| b.0.total_cmp(&a.0));
    for (rel, key, d, scale, ours_scale) in per_tensor.iter().take(6) {
        println!(
            "  gradient {key:<52} relative {rel:.3e}  max abs diff {d:.3e}  max |LeRobot| \
             {scale:.3e}  max |ours| {ours_scale:.3e}"
        );
    }
    println!(
        "gradients: {} tensors (largest |LeRobot| {global_scale:.3e}, floor {floor:.3e}); worst {} \
         relative {:.3e}",
        grads.len(),
        worst_grad.1,
        worst_grad.0
    );
    if !missing.is_empty() {
        return Err(format!("gradients present on one side only: {missing:?}").into());
    }

    Ok(worst_grad)
}

/// Our AdamW on LeRobot's gradients; returns the difference beyond one ulp of the weight
/// relative to the step's largest change, and that change.
fn check_optimizer(
    config: &ActConfig,
    params: &ActParams,
    before: &Values,
    ours_grads: &Values,
    st: &SafeTensors,
) -> Result<(f32, f32), Fail> {
    // The optimizer alone: ours given LeRobot's gradients.
    let mut on_theirs = params.clone();
    let theirs_grads = ours_grads
        .keys()
        .map(|k| {
            let g = raw(st, &format!("grad.{k}"))?.data;
            let n = g.len();
            Ok((
                k.clone(),
                Tensor::<1>::from_data(TensorData::new(g, [n]), &Device::flex()),
            ))
        })
        .collect::<Result<_, Fail>>()?;
    AdamW::lerobot(config).step(&mut on_theirs, theirs_grads)?;
    let mut optimizer_only = (0f32, String::new());
    let mut optimizer_ulps = 0u32;
    let mut optimizer_excess = 0f32;
    let mut step_change = 0f32;
    for (key, t) in on_theirs.state_dict() {
        if let Ok(theirs) = raw(st, &format!("after.{key}")) {
            let (d, _) = max_diff(&t.data, &theirs.data);
            if d > optimizer_only.0 {
                optimizer_only = (d, key.clone());
            }
            for (a, b) in t.data.iter().zip(&theirs.data) {
                optimizer_ulps = optimizer_ulps.max(ulps(*a, *b));
                // The rounding of the weight itself: `d` against one ulp of it.
                let spacing = f32::from_bits(b.abs().to_bits() + 1) - b.abs();
                optimizer_excess = optimizer_excess.max((a - b).abs() - spacing);
            }
            for (a, b) in theirs.data.iter().zip(&before[&key]) {
                step_change = step_change.max((a - b).abs());
            }
        }
    }
    let optimizer_rel = optimizer_only.0 / step_change.max(f32::MIN_POSITIVE);
    let optimizer_excess_rel = optimizer_excess.max(0.0) / step_change.max(f32::MIN_POSITIVE);
    println!(
        "AdamW alone (ours on LeRobot's gradients): max abs diff {:.3e} ({}), relative to the \
         step's largest change {step_change:.3e}: {optimizer_rel:.3e}; beyond one ulp of the \
         weight: {optimizer_excess_rel:.3e} of the step (largest distance {optimizer_ulps} ulps, \
         on a weight crossing zero)",
        optimizer_only.0, optimizer_only.1
    );

    Ok((optimizer_excess_rel, step_change))
}

/// The whole step: our weights after it; returns the worst difference relative to the step's
/// largest change, over the values whose gradients agree within 10 %, and its tensor.
fn check_step(
    after: &StateDict,
    before: &Values,
    ours_grads: &Values,
    step_change: f32,
    st: &SafeTensors,
) -> Result<(f32, String), Fail> {
    // Per tensor: (max |ours - theirs|, LeRobot's largest change of the tensor), over the
    // values whose gradient the two sides agree on within 10 %. Where they do not, the gradient
    // is float noise around an exact zero (the attention's key biases, to which the softmax is
    // invariant; the first decoder layer's self-attention over zero inputs), and AdamW's first
    // step, about `lr * g / |g|`, follows the noise's sign: those values are counted apart.
    let mut per_tensor = Vec::new();
    let mut undetermined: Vec<(usize, String)> = Vec::new();
    for (key, t) in after {
        let Ok(theirs) = raw(st, &format!("after.{key}")) else {
            // A buffer: LeRobot's step does not touch it, neither may ours.
            if t.data != before[key] {
                return Err(format!("buffer {key} changed").into());
            }
            continue;
        };
        let max_change = theirs
            .data
            .iter()
            .zip(&before[key])
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        let g_theirs = raw(st, &format!("grad.{key}"))?.data;
        let g_ours = &ours_grads[key];
        let mut d = 0f32;
        let mut n_noise = 0;
        for (i, (x, y)) in t.data.iter().zip(&theirs.data).enumerate() {
            if (g_ours[i] - g_theirs[i]).abs() <= 0.1 * g_theirs[i].abs() {
                d = d.max((x - y).abs());
            } else {
                n_noise += 1;
            }
        }
        if n_noise > 0 {
            undetermined.push((n_noise, key.clone()));
        }
        per_tensor.push((d, max_change, key.clone()));
    }
    let (d_max, _, d_key) = per_tensor
        .iter()
        .cloned()
        .max_by(|a, b| a.0.total_cmp(&b.0))
        .ok_or("no parameters")?;
    let worst_step = d_max / step_change.max(f32::MIN_POSITIVE);
    per_tensor.sort_by(|a, b| (b.0 / b.1.max(1e-30)).total_cmp(&(a.0 / a.1.max(1e-30))));
    for (d, c, key) in per_tensor.iter().take(3) {
        println!(
            "  updated {key:<53} max abs diff {d:.3e}, relative to the tensor's own largest \
             change {c:.3e}: {:.3e}",
            d / c.max(1e-30)
        );
    }
    undetermined.sort_by_key(|u| std::cmp::Reverse(u.0));
    let n_noise: usize = undetermined.iter().map(|u| u.0).sum();
    let n_all: usize = before
        .keys()
        .filter(|k| ours_grads.contains_key(*k))
        .map(|k| before[k].len())
        .sum();
    println!(
        "  {n_noise} of {n_all} values have gradients that differ by more than 10 % (noise \
         around zero), in {} tensors, most in: {:?}",
        undetermined.len(),
        undetermined.iter().take(4).collect::<Vec<_>>()
    );
    println!(
        "updated weights ({} tensors, the other values): max abs diff {d_max:.3e} ({d_key}), \
         relative to the step's largest change {step_change:.3e}: {worst_step:.3e}",
        per_tensor.len()
    );
    Ok((worst_step, d_key))
}

fn main() -> Result<(), Fail> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(ckpt), Some(file)) = (args.get(1), args.get(2)) else {
        return Err("usage: train_parity CKPT FILE".into());
    };
    let policy = ActPolicy::load(Path::new(ckpt), &Device::flex())?;
    let config = policy.config.clone();
    let vae = policy
        .model
        .vae
        .as_ref()
        .ok_or("the checkpoint has no VAE")?;
    let [_, n, d] = vae.pos_enc.dims();
    let pos_diff = report(
        "vae_encoder_pos_enc vs sinusoidal_1d",
        &values(vae.pos_enc.clone())?,
        &sinusoidal_1d(n, d),
    )?;
    let mut params = ActParams::new(&policy.model, &Device::flex());
    let bytes = std::fs::read(file)?;
    let st = SafeTensors::deserialize(&bytes)?;
    let (batch, eps) = batch_of(&config, &st, &params.device)?;

    let loss = act_loss(&params.model()?, &batch, eps)?;
    let mut worst_loss = check_forward(&loss, &st)?;
    let grads = params.gradients(&loss.total.backward());
    worst_loss = worst_loss.max(report(
        "gradient norm (before clipping)",
        &[grad_norm(&grads)],
        &raw(&st, "grad_norm")?.data,
    )?);
    let worst_grad = check_grads(&params, &grads, &st)?;

    let before: Values = params
        .state_dict()
        .into_iter()
        .map(|(k, t)| (k, t.data))
        .collect();
    let ours_grads: Values = grads
        .iter()
        .map(|(k, g)| Ok((k.clone(), values(g.clone())?)))
        .collect::<Result<_, Fail>>()?;
    let (optimizer_excess_rel, step_change) =
        check_optimizer(&config, &params, &before, &ours_grads, &st)?;
    let step = AdamW::lerobot(&config).step(&mut params, grads)?;
    println!("AdamW step: grad norm {:.6e}", step.grad_norm);
    let (worst_step, d_key) =
        check_step(&params.state_dict(), &before, &ours_grads, step_change, &st)?;

    let mut fail = Vec::new();
    if pos_diff > 1e-6 {
        fail.push(format!(
            "vae_encoder_pos_enc {pos_diff:.3e} from LeRobot's table"
        ));
    }
    if worst_loss > LOSS_TOLERANCE {
        fail.push(format!(
            "losses/posterior/chunk {worst_loss:.3e} > {LOSS_TOLERANCE:e}"
        ));
    }
    if worst_grad.0 > GRAD_TOLERANCE {
        fail.push(format!(
            "gradient {} {:.3e} > {GRAD_TOLERANCE:e}",
            worst_grad.1, worst_grad.0
        ));
    }
    if optimizer_excess_rel > OPTIMIZER_TOLERANCE {
        fail.push(format!(
            "AdamW alone: {optimizer_excess_rel:.3e} of the step beyond an ulp > \
             {OPTIMIZER_TOLERANCE:e}"
        ));
    }
    if worst_step > STEP_TOLERANCE {
        fail.push(format!(
            "step {d_key} {worst_step:.3e} > {STEP_TOLERANCE:e}"
        ));
    }
    if !fail.is_empty() {
        return Err(format!("train parity failed: {}", fail.join("; ")).into());
    }
    println!(
        "train parity: within {LOSS_TOLERANCE:e} (losses), {GRAD_TOLERANCE:e} (gradients), \
         {OPTIMIZER_TOLERANCE:e} + 1 ulp (AdamW alone), {STEP_TOLERANCE:e} (step)"
    );
    Ok(())
}
