//! The policy's own attention to the images (the decoder's cross-attention, head- and
//! query-averaged, renormalized over the image tokens) and the per-sample L1 chunk loss.

use std::path::Path;

use actgaze_act::policy::l1_chunk_loss;
use actgaze_act::{ActConfig, ActPolicy};
use burn::tensor::activation::softmax;
use burn::tensor::{Bool, Device, Tensor, TensorData};

fn t<const D: usize>(v: Vec<f32>, shape: [usize; D]) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v, shape), &Device::flex())
}

fn values<const D: usize>(x: Tensor<D>) -> Vec<f32> {
    x.into_data().try_into_vec::<f32>().expect("f32")
}

/// Two cameras (64x64 -> 2x2 and 64x96 -> 2x3 feature grids), a state, `heads` heads.
fn config(heads: usize) -> ActConfig {
    let text = format!(
        r#"{{
        "type": "act",
        "input_features": {{
            "observation.images.top": {{"type": "VISUAL", "shape": [3, 64, 64]}},
            "observation.state": {{"type": "STATE", "shape": [3]}},
            "observation.images.side": {{"type": "VISUAL", "shape": [3, 64, 96]}}
        }},
        "output_features": {{"action": {{"type": "ACTION", "shape": [4]}}}},
        "chunk_size": 5, "n_action_steps": 5,
        "vision_backbone": "resnet18", "pre_norm": false,
        "dim_model": 32, "n_heads": {heads}, "dim_feedforward": 48,
        "feedforward_activation": "relu", "n_encoder_layers": 1, "n_decoder_layers": 1,
        "use_vae": true, "latent_dim": 8, "n_vae_encoder_layers": 1,
        "temporal_ensemble_coeff": null
    }}"#
    );
    ActConfig::from_json(&text, Path::new("small.json")).expect("valid")
}

/// A deterministic, non-uniform image `[b, 3, h, w]`.
fn image(b: usize, h: usize, w: usize, phase: f32) -> Tensor<4> {
    let n = b * 3 * h * w;
    let v = (0..n)
        .map(|i| (i as f32 * 0.37 + phase).sin() * 0.8)
        .collect();
    t(v, [b, 3, h, w])
}

fn inputs(b: usize, phase: f32) -> (Vec<Tensor<4>>, Tensor<2>) {
    let images = vec![image(b, 64, 64, phase), image(b, 64, 96, phase + 1.0)];
    let state = t((0..b * 3).map(|i| i as f32 * 0.1 - 0.2).collect(), [b, 3]);
    (images, state)
}

#[test]
fn image_attention_sums_to_one_and_follows_the_image() {
    let policy = ActPolicy::random(config(2), 11, &Device::flex()).expect("builds");
    let (images, state) = inputs(2, 0.0);
    let trace = policy
        .forward_normalized(&images, Some(state.clone()), None)
        .expect("runs");
    assert_eq!(trace.n_1d_tokens, 2);
    assert_eq!(trace.feature_grids, vec![[2, 2], [2, 3]]);
    let att = trace.image_attention();
    assert_eq!(att.len(), 2);
    assert_eq!(att[0].dims(), [2, 4]);
    assert_eq!(att[1].dims(), [2, 6]);
    let a0 = values(att[0].clone());
    let a1 = values(att[1].clone());
    for s in 0..2 {
        let total: f32 =
            a0[s * 4..s * 4 + 4].iter().sum::<f32>() + a1[s * 6..s * 6 + 6].iter().sum::<f32>();
        assert!((total - 1.0).abs() < 1e-5, "sample {s} sums to {total}");
    }
    assert!(a0.iter().chain(&a1).all(|v| *v >= 0.0));
    // Another top image moves the attention.
    let (other, _) = inputs(2, 2.5);
    let changed = vec![other[0].clone(), images[1].clone()];
    let trace2 = policy
        .forward_normalized(&changed, Some(state), None)
        .expect("runs");
    let b0 = values(trace2.image_attention()[0].clone());
    let diff: f32 = a0.iter().zip(&b0).map(|(x, y)| (x - y).abs()).sum();
    assert!(diff > 1e-4, "attention did not follow the image: {diff}");
}

/// One head, one post-norm decoder layer with zero queries: recompute the cross-attention from
/// the layer's weights and the traced encoder output, and compare.
#[test]
fn image_attention_with_one_head_by_hand() {
    let policy = ActPolicy::random(config(1), 5, &Device::flex()).expect("builds");
    let (images, state) = inputs(1, 0.3);
    let trace = policy
        .forward_normalized(&images, Some(state), None)
        .expect("runs");
    let layer = &policy.model.decoder.layers[0];
    let d = 32;
    let dpos = policy.model.decoder_pos_embed.clone().unsqueeze_dim::<3>(0);
    let x = Tensor::<3>::zeros([1, 5, d], &Device::flex());
    let qk = x.clone() + dpos.clone();
    let x = layer
        .norm1
        .forward(x.clone() + layer.self_attn.forward(qk.clone(), qk, x));
    let enc_pos = trace.encoder_in_pos_embed.clone().unsqueeze_dim::<3>(0);
    let key = trace.encoder_out.clone() + enc_pos;
    let proj = |x: Tensor<3>, which: usize| {
        let w = layer
            .multihead_attn
            .in_proj_weight
            .clone()
            .narrow(0, which * d, d);
        let b = layer
            .multihead_attn
            .in_proj_bias
            .clone()
            .narrow(0, which * d, d);
        let [_, n, _] = x.dims();
        (x.reshape([n, d]).matmul(w.transpose()) + b.unsqueeze_dim(0)).reshape([1, n, d])
    };
    let q = proj(x + dpos, 0) / (d as f64).sqrt();
    let k = proj(key, 1);
    let p = values(softmax(q.matmul(k.swap_dims(1, 2)), 2)); // [1, 5, 12]
    let mut per_token = [0f64; 12];
    for row in p.chunks(12) {
        for (acc, v) in per_token.iter_mut().zip(row) {
            *acc += f64::from(*v) / 5.0;
        }
    }
    let image_total: f64 = per_token[2..].iter().sum();
    let want: Vec<f64> = per_token[2..].iter().map(|v| v / image_total).collect();
    let att = trace.image_attention();
    let got: Vec<f32> = values(att[0].clone())
        .into_iter()
        .chain(values(att[1].clone()))
        .collect();
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!((f64::from(*g) - w).abs() < 1e-5, "[{i}] {g} vs {w}");
    }
}

#[test]
fn l1_chunk_loss_by_hand() {
    // Two samples, chunk 2, dim 2.
    let pred = t(vec![0.0, 1.0, 2.0, 3.0, 1.0, 1.0, 1.0, 1.0], [2, 2, 2]);
    let target = t(vec![1.0, 1.0, 2.0, 5.0, 0.0, 0.0, 4.0, 1.0], [2, 2, 2]);
    let loss = values(l1_chunk_loss(pred.clone(), target.clone(), None).expect("fits"));
    assert_eq!(loss, vec![3.0 / 4.0, 5.0 / 4.0]);
    // Pad the second step of sample 0: its |err| of 2 drops out, the mean still over 4.
    let pad = Tensor::<2, Bool>::from_data(
        TensorData::new(vec![false, true, false, false], [2, 2]),
        &Device::flex(),
    );
    let loss = values(l1_chunk_loss(pred.clone(), target, Some(pad)).expect("fits"));
    assert_eq!(loss, vec![1.0 / 4.0, 5.0 / 4.0]);
    assert!(l1_chunk_loss(pred.clone(), pred.narrow(1, 0, 1), None).is_err());
}
