//! Training on a small randomly initialized ACT, without torch: LeRobot's loss terms, which
//! tensors get gradients, a finite-difference check of the gradients, and AdamW lowering the
//! loss on a fixed batch.

use std::path::Path;

use actgaze_act::train::{
    ActParams, AdamW, Grads, TrainBatch, act_loss, is_trainable, kl_divergence, masked_l1,
    train_step,
};
use actgaze_act::{ActConfig, ActPolicy};
use burn::tensor::{Bool, Device, Tensor, TensorData};

fn config() -> ActConfig {
    let text = r#"{
        "type": "act",
        "input_features": {
            "observation.images.front": {"type": "VISUAL", "shape": [3, 64, 64]},
            "observation.state": {"type": "STATE", "shape": [3]}
        },
        "output_features": {"action": {"type": "ACTION", "shape": [4]}},
        "chunk_size": 6, "n_action_steps": 6,
        "vision_backbone": "resnet18", "pre_norm": false,
        "dim_model": 32, "n_heads": 2, "dim_feedforward": 64,
        "feedforward_activation": "relu", "n_encoder_layers": 1, "n_decoder_layers": 1,
        "use_vae": true, "latent_dim": 8, "n_vae_encoder_layers": 2,
        "temporal_ensemble_coeff": null, "kl_weight": 10.0,
        "optimizer_lr": 1e-3, "optimizer_lr_backbone": 1e-4, "optimizer_weight_decay": 1e-4
    }"#;
    ActConfig::from_json(text, Path::new("small.json")).expect("valid")
}

const B: usize = 2;
const CHUNK: usize = 6;

fn t<const D: usize>(v: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

fn wave(n: usize, k: f32, phase: f32) -> Vec<f32> {
    (0..n).map(|i| (i as f32 * k + phase).sin()).collect()
}

/// A fixed batch: sample 1 has its last 2 steps padded.
fn batch(device: &Device) -> TrainBatch {
    let mut pad = vec![false; B * CHUNK];
    pad[CHUNK + 4] = true;
    pad[CHUNK + 5] = true;
    TrainBatch {
        images: vec![t(wave(B * 3 * 64 * 64, 0.37, 0.0), [B, 3, 64, 64], device)],
        state: Some(t(wave(B * 3, 1.1, 0.3), [B, 3], device)),
        env_state: None,
        actions: t(wave(B * CHUNK * 4, 0.7, 0.5), [B, CHUNK, 4], device),
        action_is_pad: Some(Tensor::<2, Bool>::from_data(
            TensorData::new(pad, [B, CHUNK]),
            device,
        )),
    }
}

fn eps(device: &Device) -> Tensor<2> {
    t(wave(B * 8, 2.3, 0.1), [B, 8], device)
}

fn scalar(x: Tensor<1>) -> f32 {
    x.inner().into_scalar::<f32>()
}

fn params() -> ActParams {
    let policy = ActPolicy::random(config(), 7, &Device::flex()).expect("builds");
    ActParams::new(&policy.model, &Device::flex())
}

fn loss_of(p: &ActParams) -> f32 {
    let model = p.model().expect("model");
    let batch = batch(&p.device);
    scalar(
        act_loss(&model, &batch, eps(&p.device))
            .expect("loss")
            .total,
    )
}

fn grads_of(p: &ActParams) -> Grads {
    let model = p.model().expect("model");
    let batch = batch(&p.device);
    let loss = act_loss(&model, &batch, eps(&p.device)).expect("loss");
    p.gradients(&loss.total.backward())
}

#[test]
fn kl_is_zero_at_the_prior_and_half_mu_squared_off_it() {
    let d = Device::flex();
    let zero = Tensor::<2>::zeros([3, 5], &d);
    assert_eq!(scalar(kl_divergence(zero.clone(), zero.clone())), 0.0);
    // mu = 1, log sigma^2 = 0: 0.5 per dimension, summed over 5, averaged over the batch.
    let kl = scalar(kl_divergence(Tensor::ones([3, 5], &d), zero.clone()));
    assert!((kl - 2.5).abs() < 1e-6, "{kl}");
    // mu = 0, log sigma^2 = 1: -0.5 (1 + 1 - e) per dimension.
    let kl = scalar(kl_divergence(zero, Tensor::ones([3, 5], &d)));
    let want = -0.5 * (2.0 - std::f32::consts::E) * 5.0;
    assert!((kl - want).abs() < 1e-5, "{kl} vs {want}");
}

#[test]
fn masked_l1_counts_padded_steps_as_zero() {
    let d = Device::flex();
    let pred = Tensor::<3>::zeros([1, 2, 2], &d);
    let target = t(vec![1.0, -3.0, 100.0, 100.0], [1, 2, 2], &d);
    let pad = Tensor::<2, Bool>::from_data(TensorData::new(vec![false, true], [1, 2]), &d);
    // (1 + 3 + 0 + 0) / 4: padded values are zeroed but still counted.
    let l1 = scalar(masked_l1(pred, target, Some(pad)).expect("fits"));
    assert!((l1 - 1.0).abs() < 1e-7, "{l1}");
}

#[test]
fn a_padded_target_step_changes_neither_loss_nor_posterior() {
    let p = params();
    let model = p.model().expect("model");
    let b = batch(&p.device);
    let base = act_loss(&model, &b, eps(&p.device)).expect("loss");
    let mut other = b.clone();
    // Sample 1, step 5 (padded): a wild target, seen by the VAE's action tokens too.
    let mut v = other
        .actions
        .clone()
        .into_data()
        .try_into_vec::<f32>()
        .expect("f32");
    for a in 0..4 {
        v[(CHUNK + 5) * 4 + a] = 50.0;
    }
    other.actions = t(v.clone(), [B, CHUNK, 4], &p.device);
    let changed = act_loss(&model, &other, eps(&p.device)).expect("loss");
    for (what, x, y) in [
        ("l1", base.l1.clone(), changed.l1.clone()),
        (
            "kld",
            base.kld.clone().expect("kld"),
            changed.kld.clone().expect("kld"),
        ),
        ("total", base.total.clone(), changed.total.clone()),
    ] {
        let (x, y) = (scalar(x), scalar(y));
        assert!(
            (x - y).abs() <= 1e-6 * x.abs().max(1.0),
            "{what}: {x} vs {y}"
        );
    }
    // An unpadded step does change it.
    v[(CHUNK + 3) * 4] = 50.0;
    other.actions = t(v, [B, CHUNK, 4], &p.device);
    let changed = act_loss(&model, &other, eps(&p.device)).expect("loss");
    assert!((scalar(changed.l1) - scalar(base.l1)).abs() > 1e-3);
    // The trace is there for an alignment term: one cross-attention per decoder layer.
    assert_eq!(base.output.trace.cross_attention.len(), 1);
}

#[test]
fn trainable_tensors_get_gradients_and_buffers_none() {
    let p = params();
    let grads = grads_of(&p);
    let norm = |k: &str| -> f32 {
        let g = grads
            .get(k)
            .unwrap_or_else(|| panic!("no gradient for {k}"));
        scalar(g.clone().abs().sum())
    };
    for k in [
        "model.decoder.layers.0.linear1.weight",
        "model.decoder.layers.0.multihead_attn.in_proj_weight",
        "model.encoder.layers.0.self_attn.in_proj_weight",
        "model.encoder_latent_input_proj.weight",
        "model.vae_encoder.layers.0.linear2.weight",
        "model.vae_encoder.layers.1.self_attn.in_proj_weight",
        "model.vae_encoder_cls_embed.weight",
        "model.vae_encoder_action_input_proj.weight",
        "model.vae_encoder_latent_output_proj.bias",
        "model.backbone.conv1.weight",
        "model.backbone.layer4.1.conv2.weight",
        "model.backbone.layer2.0.downsample.0.weight",
        "model.action_head.bias",
    ] {
        assert!(norm(k) > 0.0, "zero gradient for {k}");
    }
    for k in [
        "model.backbone.bn1.weight",
        "model.backbone.bn1.running_var",
        "model.backbone.layer1.0.bn2.bias",
        "model.backbone.layer3.0.downsample.1.running_mean",
        "model.vae_encoder_pos_enc",
    ] {
        assert!(!is_trainable(k), "{k} is a buffer");
        assert!(!grads.contains_key(k), "a gradient for the buffer {k}");
    }
    let trainable = p.tensors.keys().filter(|k| is_trainable(k)).count();
    assert_eq!(grads.len(), trainable, "every parameter gets a gradient");
}

/// The directional derivative along the gradient, `(L(w + h u) - L(w - h u)) / 2h` with
/// `u = g / |g|`, equals `|g|` within 10 % (f32 forward, so a central difference of a small
/// step rather than an f64 check).
#[test]
fn gradients_match_finite_differences() {
    let p = params();
    let grads = grads_of(&p);
    for (key, h) in [
        ("model.decoder.layers.0.linear1.weight", 1e-2f32),
        ("model.vae_encoder_latent_output_proj.weight", 1e-2),
        ("model.backbone.layer3.1.conv1.weight", 1e-2),
    ] {
        let g = grads[key].clone();
        let g_norm = scalar(g.clone().powi_scalar(2).sum().sqrt());
        assert!(g_norm > 0.0, "{key}");
        let u = g / g_norm;
        let at = |s: f32| {
            let mut q = p.clone();
            let w = q.tensors[key].clone().inner() + u.clone() * s;
            q.tensors.insert(key.to_string(), w.autodiff());
            loss_of(&q)
        };
        let fd = (at(h) - at(-h)) / (2.0 * h);
        assert!(
            (fd - g_norm).abs() <= 0.1 * g_norm,
            "{key}: finite difference {fd} vs gradient norm {g_norm}"
        );
    }
}

#[test]
fn adamw_steps_lower_the_loss_and_keep_the_buffers() {
    let mut p = params();
    let before = p.state_dict();
    let mut opt = AdamW::lerobot(&p.config);
    assert_eq!(
        (opt.lr, opt.lr_backbone, opt.weight_decay),
        (1e-3, 1e-4, 1e-4)
    );
    let batch = batch(&p.device);
    let mut losses = Vec::new();
    for _ in 0..4 {
        let noise = eps(&p.device);
        let (loss, report) = train_step(&mut p, &mut opt, &batch, noise).expect("step");
        assert!(report.grad_norm.is_finite() && report.grad_norm > 0.0);
        losses.push(scalar(loss.total));
    }
    losses.push(loss_of(&p));
    assert!(
        losses[4] < losses[0],
        "the loss did not go down: {losses:?}"
    );
    let after = p.state_dict();
    assert_eq!(
        before.keys().collect::<Vec<_>>(),
        after.keys().collect::<Vec<_>>()
    );
    for (k, t) in &after {
        assert_eq!(t.shape, before[k].shape, "{k}");
        if is_trainable(k) {
            assert_ne!(t.data, before[k].data, "{k} did not move");
        } else {
            assert_eq!(t.data, before[k].data, "the buffer {k} moved");
        }
    }
}

#[test]
fn the_posterior_does_not_depend_on_padded_actions_but_on_the_others() {
    let p = params();
    let model = p.model().expect("model");
    let vae = model.vae.as_ref().expect("a VAE");
    let b = batch(&p.device);
    let (mu, lv) = vae
        .forward(b.state.clone(), b.actions.clone(), b.action_is_pad.as_ref())
        .expect("runs");
    assert_eq!(mu.dims(), [B, 8]);
    assert_eq!(lv.dims(), [B, 8]);
    // Without the mask, the padded steps do count: the posterior of sample 1 changes.
    let (mu2, _) = vae
        .forward(b.state.clone(), b.actions.clone(), None)
        .expect("runs");
    let diff = |x: Tensor<2>, y: Tensor<2>| scalar((x - y).abs().max().reshape([1]));
    let row = |x: &Tensor<2>, i: usize| x.clone().narrow(0, i, 1);
    assert!(
        diff(row(&mu, 0), row(&mu2, 0)) < 1e-6,
        "sample 0 has no padding"
    );
    assert!(diff(row(&mu, 1), row(&mu2, 1)) > 1e-6, "sample 1 has");
}

#[test]
fn the_vae_position_encoding_by_hand() {
    // LeRobot's create_sinusoidal_pos_embedding(2, 4): position p, channel j:
    // p / 10000^(2 floor(j / 2) / 4), sin for even j, cos for odd.
    let pe = actgaze_act::transformer::sinusoidal_1d(2, 4);
    let want = [
        0.0,
        1.0,
        0.0,
        1.0,
        1f64.sin(),
        1f64.cos(),
        0.01f64.sin(),
        0.01f64.cos(),
    ];
    for (i, (x, y)) in pe.iter().zip(want).enumerate() {
        assert!((f64::from(*x) - y).abs() < 1e-7, "[{i}] {x} vs {y}");
    }
    // The random policy carries it as its buffer.
    let p = params();
    let n = 1 + 1 + CHUNK;
    let buffer = p.state_dict()["model.vae_encoder_pos_enc"].clone();
    assert_eq!(buffer.shape, vec![1, n, 32]);
    assert_eq!(buffer.data, actgaze_act::transformer::sinusoidal_1d(n, 32));
}
