//! Alignment loss, token modulation, and property tests of the maps and `q_hat`.

use actgaze_core::CandidateSet;
use actgaze_core::relevance_norm::{logsumexp, softmax};
use actgaze_gaze::{
    GazeHeadConfig, GazeInput, SampledCandidates, alignment_loss, candidate_distribution,
    candidate_scores, gaze_map, modulate_tokens, view_mass,
};
use actgaze_vision::to_vec;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Bool, Device, Distribution, Tensor, TensorData};
use proptest::collection::vec;
use proptest::prelude::*;

const P: usize = 256;

fn uniform(b: usize, n: usize, device: &Device) -> Tensor<2> {
    Tensor::ones([b, n], device).div_scalar(n as f32)
}

#[test]
fn alignment_loss_is_zero_for_identical_maps_and_the_squared_distance_otherwise() {
    let device = Device::flex();
    let g = gaze_map(
        Tensor::random([2, 3 * P], Distribution::Normal(0.0, 2.0), &device),
        None,
    )
    .expect("shape");
    assert_eq!(
        to_vec(alignment_loss(g.clone(), g.clone()).expect("shape")),
        vec![0.0, 0.0]
    );
    // A one-hot map against the uniform one: (1 - 1/n)^2 + (n - 1) / n^2 = 1 - 1/n.
    let n = 3 * P;
    let mut one_hot = vec![0.0f32; 2 * n];
    one_hot[5] = 1.0;
    one_hot[n + 700] = 1.0;
    let alpha = Tensor::<2>::from_data(TensorData::new(one_hot, [2, n]), &device);
    let l = to_vec(alignment_loss(alpha, uniform(2, n, &device)).expect("shape"));
    for x in l {
        assert!((x - (1.0 - 1.0 / n as f32)).abs() < 1e-6, "{x}");
    }
    let other = gaze_map(
        Tensor::random([2, 3 * P], Distribution::Normal(0.0, 2.0), &device),
        None,
    )
    .expect("shape");
    assert!(
        to_vec(alignment_loss(g.clone(), other).expect("shape"))
            .iter()
            .all(|&x| x > 0.0)
    );
    assert!(alignment_loss(g, uniform(2, 2 * P, &device)).is_err());
}

#[test]
fn modulation_by_the_uniform_map_is_the_identity() {
    let device = Device::flex();
    for views in [1, 2, 3] {
        let n = views * P;
        let tokens = Tensor::<3>::random([2, n, 5], Distribution::Normal(0.0, 1.0), &device);
        let out = modulate_tokens(tokens.clone(), uniform(2, n, &device), None).expect("shapes");
        let (a, b) = (to_vec(tokens), to_vec(out));
        let err = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        assert!(err <= 1e-6, "{views} views: {err}");
    }
    // A concentrated map amplifies its patch and suppresses the others.
    let tokens = Tensor::<3>::ones([1, P, 2], &device);
    let mut map = vec![0.0f32; P];
    map[7] = 1.0;
    let out = to_vec(
        modulate_tokens(
            tokens,
            Tensor::from_data(TensorData::new(map, [1, P]), &device),
            None,
        )
        .expect("shapes"),
    );
    assert_eq!(out[14], P as f32);
    assert_eq!(out[0], 0.0);
}

#[test]
fn modulation_with_missing_views_scales_by_the_valid_patch_count_and_leaves_missing_views_alone() {
    let device = Device::flex();
    let n = 3 * P;
    let tokens = Tensor::<3>::random([1, n, 4], Distribution::Normal(0.0, 1.0), &device);
    let valid =
        Tensor::<2, Bool>::from_data(TensorData::new(vec![true, false, true], [1, 3]), &device);
    // g_hat uniform over the two valid views.
    let g = gaze_map(Tensor::zeros([1, n], &device), Some(valid.clone())).expect("shape");
    let out = modulate_tokens(tokens.clone(), g, Some(valid)).expect("shapes");
    let (a, b) = (to_vec(tokens), to_vec(out));
    let err = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max);
    assert!(err <= 1e-6, "{err}");
}

#[test]
fn modulation_trains_the_head_through_a_downstream_loss() {
    // The ablation: a fixed "policy readout" of the modulated tokens, and a loss on it whose
    // gradient reaches the head's parameters.
    let device = Device::flex().autodiff();
    let mut head = GazeHeadConfig::new(4, 3, 1)
        .with_hidden(8)
        .init(&device)
        .expect("valid");
    let tokens = Tensor::<3>::random([2, P, 4], Distribution::Normal(0.0, 1.0), &device);
    let context = Tensor::<2>::random([2, 3], Distribution::Normal(0.0, 1.0), &device);
    let readout = |t: Tensor<3>| t.narrow(1, 0, 4).sum_dim(1).sum_dim(2).reshape([2]); // reads patches 0..4
    let loss_of = |head: &actgaze_gaze::GazeHead| {
        let out = head
            .forward(GazeInput::new(tokens.clone(), context.clone()))
            .expect("shapes");
        let modulated = modulate_tokens(tokens.clone(), out.g_hat, None).expect("shapes");
        readout(modulated).sub_scalar(100.0).square().mean()
    };
    let before = to_vec(loss_of(&head))[0];
    let mut optim = AdamWConfig::new().init();
    for _ in 0..20 {
        let grads = GradientsParams::from_grads(loss_of(&head).backward(), &head);
        assert!(!grads.is_empty(), "no gradient reached the head");
        head = optim.step(1e-2, head, grads);
    }
    let after = to_vec(loss_of(&head))[0];
    assert!(after < before, "{before} -> {after}");
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]

    #[test]
    fn q_hat_is_a_distribution_and_compares_block_masses(
        logits in vec(-30.0f32..30.0, 2 * P),
        ids in vec(0usize..225, 3),
        extra in 0usize..225,
    ) {
        let device = Device::flex();
        let set = CandidateSet::new(2, 1).expect("valid");
        let mut view0 = ids.clone();
        view0.sort_unstable();
        view0.dedup();
        let view1 = if view0.contains(&extra) { view0.clone() } else {
            let mut v = view0.clone(); v[0] = extra; v
        };
        let s = SampledCandidates::new(&set, &[vec![view0.clone(), view1]]).expect("distinct ids");
        let t = Tensor::<2>::from_data(TensorData::new(logits.clone(), [1, 2 * P]), &device);
        let scores = candidate_scores(t, s.patch_indices(&device)).expect("shapes");
        let q_hat = to_vec(candidate_distribution(scores.clone()));
        for row in q_hat.chunks(s.k()) {
            prop_assert!(row.iter().all(|&x| (0.0..=1.0).contains(&x)));
            prop_assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5, "{:?}", row);
        }
        // score - lse(all logits) = log of the block's mass under g_hat.
        let g = softmax(&logits);
        let lse_all = logsumexp(logits.iter().copied());
        let scores = to_vec(scores);
        for (j, &id) in view0.iter().enumerate() {
            let mass: f32 = set.as_slice()[id].patches().map(|p| g[p]).sum();
            prop_assert!(((scores[j] - lse_all) - mass.ln()).abs() < 1e-3);
        }
    }

    #[test]
    fn gaze_maps_are_distributions_with_no_mass_on_missing_views(
        logits in vec(-20.0f32..20.0, 3 * P),
        valid in vec(any::<bool>(), 3),
    ) {
        prop_assume!(valid.iter().any(|&v| v));
        let device = Device::flex();
        let t = Tensor::<2>::from_data(TensorData::new(logits, [1, 3 * P]), &device);
        let mask = Tensor::<2, Bool>::from_data(TensorData::new(valid.clone(), [1, 3]), &device);
        let g = gaze_map(t, Some(mask)).expect("shape");
        let mass = to_vec(view_mass(g.clone()).expect("shape"));
        let g = to_vec(g);
        prop_assert!(g.iter().all(|&x| (0.0..=1.0).contains(&x)));
        prop_assert!((mass.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        for (m, ok) in mass.iter().zip(&valid) {
            if !ok { prop_assert_eq!(*m, 0.0); }
        }
    }
}
