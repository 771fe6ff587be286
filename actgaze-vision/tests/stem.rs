//! The two patch embeddings (`vision.stem`): the convolutional stem gives the same 16x16 token
//! grid as the linear patch embedding for every side that is a multiple of 16, keeps tokens local
//! and row-major, refuses other sides naming the field, and trains (gradients reach every stem
//! weight).

use actgaze_core::config::VisionStem;
use actgaze_vision::to_vec;
use actgaze_vision::{ConvStemConfig, VisionError, VitConfig};
use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Distribution, Tensor};

const D: usize = 16;
const VIEWS: usize = 2;

fn config(side: usize, stem: VisionStem) -> VitConfig {
    VitConfig::new(side, VIEWS)
        .with_d_model(D)
        .with_layers(1)
        .with_heads(2)
        .with_stem(stem)
}

/// Parameter paths and shapes, in traversal order.
#[derive(Default)]
struct Names {
    path: Vec<String>,
    out: Vec<(String, Vec<usize>)>,
}

impl ModuleVisitor for Names {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const N: usize>(&mut self, param: &Param<Tensor<N>>) {
        self.out
            .push((self.path.join("."), param.val().dims().to_vec()));
    }
}

fn names<M: Module>(module: &M) -> Vec<(String, Vec<usize>)> {
    let mut v = Names::default();
    module.visit(&mut v);
    v.out
}

#[test]
fn the_conv_stem_gives_256_tokens_per_view_for_sides_32_64_96_and_128() {
    let device = Device::flex();
    for side in [32, 64, 96, 128] {
        let vit = config(side, VisionStem::Conv).init(&device).expect("valid");
        let images = Tensor::<5>::random(
            [2, VIEWS, 3, side, side],
            Distribution::Uniform(0.0, 1.0),
            &device,
        );
        let tokens = vit.forward(images).expect("encodes");
        assert_eq!(tokens.dims(), [2, VIEWS * 256, D], "side {side}");
        let values = to_vec(tokens);
        assert!(values.iter().all(|v| v.is_finite()), "side {side}");
        // The stem's parameters are the planned layers plus the projection, and nothing of the
        // linear patch embedding.
        let table = names(&vit);
        assert!(table.iter().all(|(n, _)| !n.starts_with("patch_embed")));
        let layers = ConvStemConfig::new(side / 16, D).layers();
        let convs: Vec<_> = table
            .iter()
            .filter(|(n, _)| n.starts_with("stem.convs.") && n.ends_with(".weight"))
            .map(|(_, s)| s.clone())
            .collect();
        let planned: Vec<_> = layers
            .iter()
            .map(|l| vec![l.channels_out, l.channels_in, l.kernel, l.kernel])
            .collect();
        assert_eq!(convs, planned, "side {side}");
        let last = layers.last().map_or(3, |l| l.channels_out);
        assert!(
            table.contains(&("stem.proj.weight".to_string(), vec![D, last, 1, 1])),
            "side {side}: {table:?}"
        );
    }
}

#[test]
fn the_linear_stem_is_the_original_patch_embedding() {
    let device = Device::flex();
    let vit = config(64, VisionStem::Linear).init(&device).expect("valid");
    let table = names(&vit);
    assert_eq!(
        table[0],
        ("patch_embed.weight".to_string(), vec![3 * 4 * 4, D])
    );
    assert_eq!(table[1], ("patch_embed.bias".to_string(), vec![D]));
    assert!(table.iter().all(|(n, _)| !n.starts_with("stem")));
    let conv = config(64, VisionStem::Conv).init(&device).expect("valid");
    // 3x3 3->16, 3x3 16->16 (capped at d_model), 1x1 16->16, with biases.
    let stem = (9 * 3 * 16 + 16) + (9 * 16 * 16 + 16) + (16 * 16 + 16);
    assert_eq!(
        conv.num_params() - vit.num_params(),
        stem - (3 * 4 * 4 * D + D)
    );
}

#[test]
fn the_conv_stem_refuses_a_side_that_is_not_a_multiple_of_16_naming_the_field() {
    let device = Device::flex();
    for side in [72, 100, 8] {
        let err = config(side, VisionStem::Conv)
            .init(&device)
            .expect_err("not a multiple of 16");
        assert!(
            matches!(err, VisionError::ImageSide { side: s } if s == side),
            "{err}"
        );
        let msg = err.to_string();
        assert!(
            msg.contains("image_side") && msg.contains(&side.to_string()),
            "{msg}"
        );
    }
    // A stem built for 64 px refuses 72 px images at forward time.
    let vit = config(64, VisionStem::Conv).init(&device).expect("valid");
    let err = vit
        .forward(Tensor::zeros([1, VIEWS, 3, 72, 72], &device))
        .expect_err("72 px");
    assert!(err.to_string().contains("image_side"), "{err}");
}

/// The tokens whose values change when the pixels of grid cell (`row`, `col`) of view 0 change,
/// as `(row, col)` pairs, for an encoder without blocks (LayerNorm is per token).
fn changed_tokens(stem: VisionStem, row: usize, col: usize) -> Vec<(usize, usize)> {
    let device = Device::flex();
    device.seed(5);
    let side = 64;
    let p = side / 16;
    let vit = config(side, stem)
        .with_layers(0)
        .init(&device)
        .expect("valid");
    let images = Tensor::<5>::random(
        [1, 1, 3, side, side],
        Distribution::Uniform(0.0, 1.0),
        &device,
    );
    let patch = Tensor::<5>::random([1, 1, 3, p, p], Distribution::Uniform(0.0, 1.0), &device);
    let (r, c) = (row * p, col * p);
    let changed = images
        .clone()
        .slice_assign([0..1, 0..1, 0..3, r..r + p, c..c + p], patch);
    let a = to_vec(vit.encode_views(images, &[0]).expect("encodes"));
    let b = to_vec(vit.encode_views(changed, &[0]).expect("encodes"));
    (0..256)
        .filter(|&i| (0..D).any(|k| (a[i * D + k] - b[i * D + k]).abs() > 1e-6))
        .map(|i| (i / 16, i % 16))
        .collect()
}

#[test]
fn tokens_are_row_major_and_local_with_either_stem() {
    // The linear embedding sees its own patch only.
    assert_eq!(changed_tokens(VisionStem::Linear, 2, 11), vec![(2, 11)]);
    // Two 3x3 stride-2 convolutions (padding 1) see one pixel beyond the bottom and right
    // edges of their cell: cell (r, c)'s pixels reach tokens r..=r+1 x c..=c+1.
    let conv = changed_tokens(VisionStem::Conv, 2, 11);
    assert!(conv.contains(&(2, 11)), "{conv:?}");
    assert!(
        conv.iter()
            .all(|&(r, c)| (2..=3).contains(&r) && (11..=12).contains(&c)),
        "{conv:?}"
    );
}

struct StemGrads<'a> {
    grads: &'a GradientsParams,
    path: Vec<String>,
    /// `(path, sum of |gradient|)` of every stem parameter; `None` when it got no gradient.
    out: Vec<(String, Option<f32>)>,
}

impl ModuleVisitor for StemGrads<'_> {
    fn enter_module(&mut self, name: &str, _container_type: &str) {
        self.path.push(name.to_string());
    }

    fn exit_module(&mut self, _name: &str, _container_type: &str) {
        self.path.pop();
    }

    fn visit_float<const N: usize>(&mut self, param: &Param<Tensor<N>>) {
        let path = self.path.join(".");
        if path.starts_with("stem.") {
            let g = self
                .grads
                .get::<N>(param.id)
                .map(|g| to_vec(g.abs().sum())[0]);
            self.out.push((path, g));
        }
    }
}

#[test]
fn gradients_reach_every_weight_of_the_conv_stem() {
    // 96 px: a stride-2 and a stride-3 layer, then the projection.
    let device = Device::flex().autodiff();
    let vit = config(96, VisionStem::Conv).init(&device).expect("valid");
    let images = Tensor::<5>::random(
        [2, VIEWS, 3, 96, 96],
        Distribution::Uniform(0.0, 1.0),
        &device,
    );
    let tokens = vit.forward(images).expect("encodes");
    let weights = Tensor::<3>::random(tokens.dims(), Distribution::Normal(0.0, 1.0), &device);
    let grads = GradientsParams::from_grads((tokens * weights).sum().backward(), &vit);
    let mut v = StemGrads {
        grads: &grads,
        path: Vec::new(),
        out: Vec::new(),
    };
    vit.visit(&mut v);
    // Two convolutions and the projection, each a weight and a bias.
    assert_eq!(v.out.len(), 6, "{:?}", v.out);
    for (path, g) in &v.out {
        assert!(g.is_some_and(|g| g > 0.0), "{path}: {g:?}");
    }
}

#[test]
fn the_flops_estimate_follows_the_stem() {
    let linear = config(64, VisionStem::Linear).flops_per_view();
    let conv = config(64, VisionStem::Conv).flops_per_view();
    // Without blocks the linear estimate is the patch embedding alone.
    let patch = config(64, VisionStem::Linear)
        .with_layers(0)
        .flops_per_view();
    assert_eq!(patch, 2 * 256 * 3 * 16 * D as u64);
    assert!(linear > patch);
    assert_eq!(
        conv - linear,
        ConvStemConfig::new(4, D).flops() - 2 * 256 * 48 * D as u64
    );
}
