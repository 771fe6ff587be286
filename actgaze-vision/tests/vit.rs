//! Integration tests of the ViT encoder: sizes, view-major layout, view independence, and the
//! single-view recomputation path Stage II relies on.

use actgaze_vision::{VisionError, VitConfig, splice_view};
use burn::tensor::{Device, Distribution, Tensor};

fn config() -> VitConfig {
    VitConfig::new(32, 3)
        .with_d_model(16)
        .with_layers(2)
        .with_heads(2)
}

fn images(device: &Device) -> Tensor<5> {
    Tensor::random([2, 3, 3, 32, 32], Distribution::Uniform(0.0, 1.0), device)
}

fn max_abs_diff(a: Tensor<3>, b: Tensor<3>) -> f32 {
    let v: Vec<f32> = (a - b).abs().try_into_vec_as::<f32>().expect("f32");
    v.into_iter().fold(0.0, f32::max)
}

#[test]
fn rejects_a_side_of_60_and_other_non_multiples_of_16() {
    let device = Device::flex();
    for side in [60, 0, 40] {
        let err = VitConfig::new(side, 3)
            .init(&device)
            .expect_err("not a multiple of 16");
        assert!(
            matches!(err, VisionError::ImageSide { side: s } if s == side),
            "{err}"
        );
    }
    // An encoder built for 32 px also rejects 60 px images at forward time.
    let vit = config().init(&device).expect("valid");
    let bad = Tensor::<5>::zeros([1, 3, 3, 60, 60], &device);
    let err = vit.forward(bad).expect_err("60 px");
    assert!(err.to_string().contains("60"), "{err}");
    assert!(
        VitConfig::new(32, 3)
            .with_d_model(16)
            .with_heads(3)
            .init(&device)
            .is_err()
    );
}

#[test]
fn output_is_view_major_with_256_tokens_per_view() {
    let device = Device::flex();
    let vit = config().init(&device).expect("valid");
    let x = images(&device);
    let all = vit.forward(x.clone()).expect("encodes");
    assert_eq!(all.dims(), [2, 3 * 256, 16]);
    for v in 0..3 {
        let one = vit
            .encode_views(x.clone().narrow(1, v, 1), &[v])
            .expect("encodes one view");
        assert_eq!(one.dims(), [2, 256, 16]);
        let slice = all.clone().narrow(1, v * 256, 256);
        assert!(max_abs_diff(one, slice) < 1e-5, "view {v}");
    }
}

#[test]
fn views_are_encoded_independently_and_splicing_one_view_matches_a_full_pass() {
    let device = Device::flex();
    let vit = config().init(&device).expect("valid");
    let x = images(&device);
    let clean = vit.forward(x.clone()).expect("encodes");
    // Intervene on view 1 only.
    let masked_view = Tensor::<5>::zeros([2, 1, 3, 32, 32], &device);
    let intervened = x
        .clone()
        .slice_assign([0..2, 1..2, 0..3, 0..32, 0..32], masked_view.clone());
    let full = vit.forward(intervened).expect("encodes");
    assert_eq!(
        max_abs_diff(
            full.clone().narrow(1, 0, 256),
            clean.clone().narrow(1, 0, 256)
        ),
        0.0
    );
    assert_eq!(
        max_abs_diff(
            full.clone().narrow(1, 512, 256),
            clean.clone().narrow(1, 512, 256)
        ),
        0.0
    );
    assert!(
        max_abs_diff(
            full.clone().narrow(1, 256, 256),
            clean.clone().narrow(1, 256, 256)
        ) > 1e-3
    );
    let recomputed = vit.encode_views(masked_view, &[1]).expect("one view");
    let spliced = splice_view(clean, 1, recomputed).expect("splices");
    assert!(max_abs_diff(spliced, full) < 1e-5);
}

#[test]
fn view_embeddings_distinguish_views() {
    let device = Device::flex();
    let vit = config().init(&device).expect("valid");
    let x = images(&device).narrow(1, 0, 1);
    let as0 = vit.encode_views(x.clone(), &[0]).expect("view 0");
    let as2 = vit.encode_views(x.clone(), &[2]).expect("view 2");
    assert!(max_abs_diff(as0, as2) > 1e-4);
    assert!(matches!(
        vit.encode_views(x, &[3]),
        Err(VisionError::ViewIndex { view: 3, views: 3 })
    ));
}

#[test]
fn flops_grow_with_depth() {
    let one = config().with_layers(1).flops_per_view();
    let two = config().with_layers(2).flops_per_view();
    assert!(two > one && one > 0);
}
