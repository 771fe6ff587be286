//! The position embedding's two initializations (`vision.pos_embed`): the 2-D sine-cosine table
//! codes the grid row in its first half and the column in its second, and the encoder starts
//! from it exactly; the random start is small and differs.

use actgaze_core::config::PositionInit;
use actgaze_core::{GRID, PATCHES_PER_VIEW};
use actgaze_vision::{VitConfig, sincos_table};
use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};

const D: usize = 16;

#[test]
fn the_sincos_table_codes_row_then_column_at_geometric_frequencies() {
    let t = sincos_table(D);
    assert_eq!(t.len(), PATCHES_PER_VIEW * D);
    let q = D / 4;
    let row = |i: usize| &t[i * D..(i + 1) * D];
    for i in 0..PATCHES_PER_VIEW {
        let (r, c) = ((i / GRID) as f64, (i % GRID) as f64);
        for k in 0..q {
            let w = 10000f64.powf(-(k as f64) / q as f64);
            let expect = [(r * w).sin(), (r * w).cos(), (c * w).sin(), (c * w).cos()];
            let got = [
                row(i)[k],
                row(i)[q + k],
                row(i)[2 * q + k],
                row(i)[3 * q + k],
            ];
            for (g, e) in got.iter().zip(expect) {
                assert!((f64::from(*g) - e).abs() < 1e-6, "token {i}, frequency {k}");
            }
        }
    }
    // Tokens of one grid row share the first half and differ in the second.
    assert_eq!(row(17)[..2 * q], row(30)[..2 * q]);
    assert_ne!(row(17)[2 * q..], row(30)[2 * q..]);
    // Every token has its own code.
    for i in 0..PATCHES_PER_VIEW {
        for j in 0..i {
            assert_ne!(row(i), row(j), "tokens {i} and {j}");
        }
    }
}

#[derive(Default)]
struct PosEmbed(Vec<f32>);

impl ModuleVisitor for PosEmbed {
    fn visit_float<const N: usize>(&mut self, param: &Param<Tensor<N>>) {
        if param.val().dims() == [PATCHES_PER_VIEW, D][..N.min(2)] && N == 2 {
            self.0 = param.val().try_into_vec_as::<f32>().expect("f32");
        }
    }
}

fn pos_embed(init: PositionInit) -> Vec<f32> {
    let device = Device::flex();
    device.seed(3);
    let vit = VitConfig::new(32, 2)
        .with_d_model(D)
        .with_layers(1)
        .with_heads(2)
        .with_pos_embed(init)
        .init(&device)
        .expect("valid");
    let mut v = PosEmbed::default();
    vit.visit(&mut v);
    v.0
}

#[test]
fn the_encoder_starts_from_the_table_or_from_small_random_rows() {
    assert_eq!(pos_embed(PositionInit::Sincos), sincos_table(D));
    let random = pos_embed(PositionInit::Random);
    assert_eq!(random.len(), PATCHES_PER_VIEW * D);
    assert!(random.iter().all(|v| v.abs() < 0.2), "std 0.02 rows");
    assert_ne!(random, sincos_table(D));
}
