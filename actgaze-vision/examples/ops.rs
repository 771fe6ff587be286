//! Times each fused op against its decomposed reference at the quick preset's shapes (ViT
//! attention of `SEQS` sequences of 256 tokens, 4 heads of 16; LayerNorm over 64; GELU over
//! 128; the action expert's softmax over 776 keys): `cargo run --release -p actgaze-vision
//! --example ops [SEQS]`, `ONLY=fused|decomposed` for one side (to profile).
use std::time::Instant;

use actgaze_vision::attention::{attention_decomposed, softmax_decomposed};
use actgaze_vision::{Kernels, attention, gelu, layer_norm, softmax};
use burn::module::Module;
use burn::nn::LayerNormConfig;
use burn::tensor::{Device, Distribution, Tensor};

fn time(label: &str, mut f: impl FnMut()) {
    f();
    let mut v: Vec<f64> = (0..7)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    v.sort_by(f64::total_cmp);
    println!("{label:<40} {:8.2} ms", v[3]);
}

fn main() {
    let device = Device::flex().autodiff();
    let seqs: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(6);
    let q = Tensor::<4>::random([seqs, 4, 256, 16], Distribution::Normal(0.0, 1.0), &device);
    let k = Tensor::<4>::random([seqs, 4, 256, 16], Distribution::Normal(0.0, 1.0), &device);
    let v = Tensor::<4>::random([seqs, 4, 256, 16], Distribution::Normal(0.0, 1.0), &device);
    let only = std::env::var("ONLY").ok();
    for fused in [true, false] {
        if only
            .as_deref()
            .is_some_and(|o| o != if fused { "fused" } else { "decomposed" })
        {
            continue;
        }
        let kernels = if fused {
            Kernels::Fused
        } else {
            Kernels::Decomposed
        };
        let tag = if fused { "fused" } else { "decomposed" };
        time(&format!("attention fwd+bwd {tag}"), || {
            let q = q.clone().require_grad();
            let out = if fused {
                attention(q.clone(), k.clone(), v.clone(), None, kernels)
            } else {
                attention_decomposed(q.clone(), k.clone(), v.clone(), None)
            };
            let g = out.sum().backward();
            let _ = q.grad(&g).expect("g").into_data();
        });
        let x = Tensor::<3>::random([seqs, 256, 64], Distribution::Normal(0.0, 1.0), &device);
        let norm = LayerNormConfig::new(64).init(&device);
        time(&format!("layer_norm fwd+bwd {tag}"), || {
            let x = x.clone().require_grad();
            let y = layer_norm(&norm, x.clone(), kernels);
            let g = y.sum().backward();
            let _ = x.grad(&g).expect("g").into_data();
        });
        let h = Tensor::<3>::random([seqs, 256, 128], Distribution::Normal(0.0, 1.0), &device);
        time(&format!("gelu fwd+bwd {tag}"), || {
            let x = h.clone().require_grad();
            let y = gelu(x.clone(), kernels);
            let g = y.sum().backward();
            let _ = x.grad(&g).expect("g").into_data();
        });
        let s = Tensor::<4>::random([2, 4, 8, 776], Distribution::Normal(0.0, 1.0), &device);
        time(&format!("softmax fwd+bwd {tag}"), || {
            let x = s.clone().require_grad();
            let y = if fused {
                softmax(x.clone(), 3, kernels)
            } else {
                softmax_decomposed(x.clone(), 3)
            };
            let g = y.sum().backward();
            let _ = x.grad(&g).expect("g").into_data();
        });
        let xi = x.clone().without_autodiff();
        time(&format!("layer_norm fwd (inference) {tag}"), || {
            let _ = layer_norm(&norm.valid(), xi.clone(), kernels).into_data();
        });
        let hi = h.clone().without_autodiff();
        time(&format!("gelu fwd (inference) {tag}"), || {
            let _ = gelu(hi.clone(), kernels).into_data();
        });
    }
}
