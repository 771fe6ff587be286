//! Model-level tests of the network: loss determinism, alpha, prefix independence from the
//! action inputs, cached sampling, and the precomputed-token paths Stage II uses.

mod common;

use actgaze_policy::{PolicyError, TokenObservation, Tokenizer, ViewChange};
use actgaze_vision::{Kernels, splice_view};
use burn::module::Module;
use burn::tensor::{Device, Int, Tensor, TensorData};
use common::*;

#[test]
fn same_time_and_noise_give_identical_per_sample_losses() {
    let device = Device::flex();
    let net = config(0).init(&device).expect("valid config");
    let obs = Frames::random(3, 1).observation(&device);
    let f = flow(3, 2, &device);
    let a = to_vec(net.loss(&obs, &f).expect("loss").per_sample);
    let b = to_vec(net.loss(&obs, &f).expect("loss").per_sample);
    assert_eq!(a.len(), 3);
    assert_eq!(a, b);
    let other = flow(3, 3, &device);
    let c = to_vec(net.loss(&obs, &other).expect("loss").per_sample);
    assert_ne!(a, c, "a different (t, noise) must change the loss");
}

#[test]
fn alpha_is_a_distribution_over_vision_tokens_that_follows_the_image() {
    let device = Device::flex();
    let net = config(0).init(&device).expect("valid config");
    let mut frames = Frames::random(2, 4);
    let f = flow(2, 5, &device);
    let alpha = net
        .loss(&frames.observation(&device), &f)
        .expect("loss")
        .alpha;
    assert_eq!(alpha.dims(), [2, VIEWS * 256]);
    let values = to_vec(alpha.clone());
    assert!(values.iter().all(|&a| a >= 0.0));
    for row in values.chunks(VIEWS * 256) {
        let sum: f32 = row.iter().sum();
        assert!((sum - 1.0).abs() < 1e-4, "row sums to {sum}");
    }
    // Brighten one corner of view 1 in sample 0.
    let data = frames.images[0].as_mut_slice();
    for px in &mut data[3 * SIDE * SIDE..3 * SIDE * SIDE + 200] {
        *px = 1.0 - *px;
    }
    let changed = net
        .loss(&frames.observation(&device), &f)
        .expect("loss")
        .alpha;
    assert!(
        max_abs_diff(
            alpha.clone().narrow(0, 0, 1),
            changed.clone().narrow(0, 0, 1)
        ) > 1e-7
    );
    assert_eq!(
        max_abs_diff(alpha.narrow(0, 1, 1), changed.narrow(0, 1, 1)),
        0.0,
        "sample 1 is untouched"
    );
}

#[test]
fn alpha_is_differentiable_down_to_the_images() {
    let device = Device::flex().autodiff();
    let net = config(0).init(&device).expect("valid config");
    let mut obs = Frames::random(2, 6).observation(&device);
    obs.images = obs.images.require_grad();
    let out = net.loss(&obs, &flow(2, 7, &device)).expect("loss");
    let grads = out.alpha.square().sum().backward();
    let g = obs.images.grad(&grads).expect("alpha reaches the images");
    assert!(to_vec(g.abs().sum())[0] > 0.0);
}

#[test]
fn action_inputs_leave_the_prefix_unchanged() {
    let device = Device::flex();
    let net = config(1).init(&device).expect("valid config");
    let obs = Frames::random(2, 8).observation(&device);
    let prefix = net.prefix(&obs).expect("prefix");
    let (f9, f10) = (flow(2, 9, &device), flow(2, 10, &device));
    let a = net.loss(&prefix, &f9).expect("loss");
    let b = net.loss(&prefix, &f10).expect("loss");
    assert!(
        max_abs_diff(a.velocity.clone(), b.velocity) > 1e-4,
        "the expert must see the action inputs"
    );
    // From the images, the same pass as from the prefix: the prefix does not see the actions.
    let from_images = net.loss(&obs, &f9).expect("loss");
    assert_eq!(max_abs_diff(from_images.velocity, a.velocity), 0.0);
    assert_eq!(
        max_abs_diff(from_images.per_sample, a.per_sample.clone()),
        0.0
    );
    // The cached prefix keys/values are those of the prefix alone.
    let cache = net.cache(&prefix);
    let again = net.cache(&net.prefix(&obs).expect("prefix"));
    for (x, y) in cache.layers.iter().zip(&again.layers) {
        assert_eq!(max_abs_diff(x.key_t.clone(), y.key_t.clone()), 0.0);
        assert_eq!(max_abs_diff(x.value.clone(), y.value.clone()), 0.0);
    }
    // The expert's cache as the input is the prefix's pass.
    let from_cache = net.loss(&cache, &f9).expect("loss");
    assert_eq!(max_abs_diff(from_cache.per_sample, a.per_sample), 0.0);
}

#[test]
fn padded_instruction_positions_are_never_attended() {
    let device = Device::flex();
    let net = config(1).init(&device).expect("valid config");
    let obs = Frames::random(2, 11).observation(&device);
    let f = flow(2, 12, &device);
    let base = net.loss(&obs, &f).expect("loss");
    // Overwrite the ids at padding positions with a real word's id: nothing may change.
    let mut changed = obs.clone();
    let pad = obs.language.padding.clone().int();
    changed.language.ids = obs.language.ids.clone() + pad.mul_scalar(3);
    let after = net.loss(&changed, &f).expect("loss");
    assert!(max_abs_diff(base.per_sample.clone(), after.per_sample) < 1e-6);
    // Changing a real token (the first word, known to the tokenizer) to UNK does change it.
    let unk =
        Tensor::<2, Int>::from_data(TensorData::new(vec![Tokenizer::UNK; 2], [2, 1]), &device);
    changed.language.ids = obs.language.ids.clone().slice_assign([0..2, 0..1], unk);
    let real = net.loss(&changed, &f).expect("loss");
    assert!(max_abs_diff(base.per_sample, real.per_sample) > 1e-7);
}

#[test]
fn cached_and_uncached_sampling_agree() {
    let device = Device::flex();
    let net = config(1).init(&device).expect("valid config");
    let obs = Frames::random(2, 13).observation(&device);
    let noise = flow(2, 14, &device).noise;
    let cached = net.sample(&obs, noise.clone()).expect("sample");
    let uncached = net.sample_uncached(&obs, noise.clone()).expect("sample");
    assert_eq!(cached.actions.dims(), [2, CHUNK, ACTION]);
    assert!(max_abs_diff(cached.actions.clone(), uncached.actions) < 1e-5);
    assert!(max_abs_diff(cached.alpha.clone(), uncached.alpha) < 1e-6);
    assert!(
        max_abs_diff(cached.actions, noise) > 1e-3,
        "sampling moved away from the noise"
    );
    let sums = to_vec(cached.alpha.sum_dim(1));
    assert!(sums.iter().all(|s| (s - 1.0).abs() < 1e-4), "{sums:?}");
}

#[test]
fn loss_from_precomputed_tokens_equals_loss_from_images() {
    for prefix_layers in [0, 1] {
        let device = Device::flex();
        let net = config(prefix_layers).init(&device).expect("valid config");
        let obs = Frames::random(2, 15).observation(&device);
        let f = flow(2, 16, &device);
        let from_images = net.loss(&obs, &f).expect("loss");
        let tokens = net.encode_vision(obs.images.clone()).expect("encodes");
        let from_tokens = net.loss(&obs.with_tokens(tokens), &f).expect("loss");
        assert!(max_abs_diff(from_images.per_sample, from_tokens.per_sample) < 1e-6);
        assert!(max_abs_diff(from_images.alpha, from_tokens.alpha) < 1e-7);
    }
}

#[test]
fn recomputing_one_view_matches_a_full_pass_on_the_intervened_images() {
    let device = Device::flex();
    let net = config(0).init(&device).expect("valid config");
    let obs = Frames::random(2, 17).observation(&device);
    let f = flow(2, 18, &device);
    let clean_tokens = net.encode_vision(obs.images.clone()).expect("encodes");
    // Camera mask on view 0 for the whole batch: encode the masked view once and broadcast it.
    let masked = Tensor::<5>::zeros([1, 1, 3, SIDE, SIDE], &device);
    let masked_tokens = net
        .encode_views(masked, &[0])
        .expect("one view")
        .repeat_dim(0, 2);
    let spliced = splice_view(clean_tokens, 0, masked_tokens).expect("splices");
    let via_tokens = net
        .loss(
            &TokenObservation {
                vision_tokens: spliced,
                state: obs.state.clone(),
                language: obs.language.clone(),
            },
            &f,
        )
        .expect("loss");
    let mut intervened = obs.clone();
    intervened.images = obs.images.clone().slice_assign(
        [0..2, 0..1, 0..3, 0..SIDE, 0..SIDE],
        Tensor::zeros([2, 1, 3, SIDE, SIDE], &device),
    );
    let full = net.loss(&intervened, &f).expect("loss");
    assert!(max_abs_diff(via_tokens.per_sample.clone(), full.per_sample) < 1e-5);
    let clean = net.loss(&obs, &f).expect("loss");
    assert!(
        max_abs_diff(via_tokens.per_sample, clean.per_sample) > 1e-7,
        "masking a view changes L_act"
    );
}

#[test]
fn variant_caches_equal_the_caches_of_the_spliced_prefixes() {
    let device = Device::flex();
    let net = config(0).init(&device).expect("valid config");
    let b = 3;
    let obs = Frames::random(b, 21).observation(&device);
    let clean_tokens = net.encode_vision(obs.images.clone()).expect("encodes");
    let other = Frames::random(b, 22).observation(&device);
    let other_tokens = net.encode_vision(other.images.clone()).expect("encodes");
    // View 0 (the first block of keys) from other frames, view 1 (followed by the language and
    // state keys) shared by the batch, and view 1 from other frames.
    let view = |v: usize| other_tokens.clone().narrow(1, v * 256, 256);
    let changes = vec![
        ViewChange {
            view: 0,
            tokens: view(0),
        },
        ViewChange {
            view: 1,
            tokens: view(1).narrow(0, 0, 1),
        },
        ViewChange {
            view: 1,
            tokens: view(1),
        },
    ];
    let clean = net
        .prefix_from_tokens(&obs.with_tokens(clean_tokens.clone()))
        .expect("prefix");
    let spliced = net.variant_cache(&clean, &changes).expect("variant cache");
    let mut variants = vec![clean_tokens.clone()];
    for c in &changes {
        let t = c.tokens.clone().repeat_dim(0, b / c.tokens.dims()[0]);
        variants.push(splice_view(clean_tokens.clone(), c.view, t).expect("splices"));
    }
    let n = variants.len();
    let stacked = TokenObservation {
        vision_tokens: Tensor::cat(variants, 0),
        state: obs.state.clone().repeat_dim(0, n),
        language: obs.language.repeat_batch(n),
    };
    let full = net.cache(&net.prefix_from_tokens(&stacked).expect("prefix"));
    assert_eq!(spliced.layers.len(), 2);
    for (a, e) in spliced.layers.iter().zip(&full.layers) {
        assert_eq!(a.key_t.dims(), e.key_t.dims());
        assert!(max_abs_diff(a.key_t.clone(), e.key_t.clone()) < 1e-6);
        assert!(max_abs_diff(a.value.clone(), e.value.clone()) < 1e-6);
    }
    assert_eq!(
        max_abs_diff(spliced.key_bias.clone(), full.key_bias.clone()),
        0.0
    );
    // The state embedding (on by default) of every variant is its frame's: the clean batch's,
    // repeated in the same order as the prefixes were stacked.
    let (a, e) = (
        spliced.state_embedding.clone().expect("state_to_actions"),
        full.state_embedding.clone().expect("state_to_actions"),
    );
    assert_eq!(a.dims(), [n * b, 1, 16]);
    assert!(max_abs_diff(a.clone(), e) < 1e-6);
    assert!(
        max_abs_diff(a.clone().narrow(0, 0, 1), a.narrow(0, 1, 1)) > 1e-4,
        "the frames' states differ, so a wrong order would show"
    );
    let f = flow(b, 23, &device).repeat_batch(n);
    let from_cache = net.loss(&spliced, &f).expect("loss");
    let from_tokens = net.loss(&stacked, &f).expect("loss");
    assert!(max_abs_diff(from_cache.per_sample.clone(), from_tokens.per_sample) < 1e-6);
    assert!(max_abs_diff(from_cache.alpha, from_tokens.alpha) < 1e-7);
    let per = to_vec(from_cache.per_sample);
    assert!(
        per[..b]
            .iter()
            .zip(&per[b..2 * b])
            .any(|(x, y)| (x - y).abs() > 1e-7),
        "a changed view changes L_act"
    );

    // Bad views and shapes are named; prefix layers make keys depend on every token.
    let bad = [ViewChange {
        view: VIEWS,
        tokens: view(0),
    }];
    let err = net
        .variant_cache(&clean, &bad)
        .expect_err("view out of range");
    assert!(err.to_string().contains("changes[0] (view 2)"), "{err}");
    let bad = [ViewChange {
        view: 0,
        tokens: view(0).narrow(0, 0, 2),
    }];
    assert!(matches!(
        net.variant_cache(&clean, &bad),
        Err(PolicyError::Shape { .. })
    ));
    let layered = config(1).init(&device).expect("valid config");
    assert!(!layered.token_local_prefix());
    let prefix = layered
        .prefix_from_tokens(&obs.with_tokens(clean_tokens))
        .expect("prefix");
    let err = layered
        .variant_cache(&prefix, &changes)
        .expect_err("prefix layers");
    assert!(err.to_string().contains("policy.prefix_layers"), "{err}");
}

#[test]
fn mismatched_inputs_are_rejected_with_the_field_named() {
    let device = Device::flex();
    let net = config(0).init(&device).expect("valid config");
    let mut obs = Frames::random(2, 19).observation(&device);
    let f = flow(2, 20, &device);
    obs.state = Tensor::zeros([2, STATE + 1], &device);
    let err = net.loss(&obs, &f).expect_err("bad state");
    assert!(
        matches!(&err, PolicyError::Shape { what, .. } if what == "observation.state"),
        "{err}"
    );
    let obs = Frames::random(2, 19).observation(&device);
    let err = net
        .loss(&obs, &flow(3, 20, &device))
        .expect_err("bad batch");
    assert!(err.to_string().contains("flow.actions"), "{err}");
    let err = net
        .sample(&obs, Tensor::zeros([2, CHUNK + 1, ACTION], &device))
        .expect_err("bad noise");
    assert!(err.to_string().contains("noise"), "{err}");
    let mut bad = config(0);
    bad.policy.execute_steps = CHUNK + 1;
    let err = bad.init(&device).expect_err("execute_steps > chunk");
    assert!(err.to_string().contains("policy.execute_steps"), "{err}");
}

#[test]
fn parameter_count_and_flops_are_positive_and_consistent() {
    let device = Device::flex();
    let cfg = config(0);
    let net = cfg.init(&device).expect("valid config");
    assert!(burn::module::Module::num_params(&net) > 1000);
    let flops = cfg.flops();
    assert_eq!(flops.train_step, 3 * flops.train_forward);
    assert!(flops.inference > flops.expert_step * cfg.policy.inference_steps as u64);
    let deeper = config(1).flops();
    assert!(deeper.prefix > flops.prefix);
}

#[test]
fn prefix_layout_and_context_vector() {
    let device = Device::flex();
    let cfg = config(0);
    let net = cfg.init(&device).expect("valid config");
    let obs = Frames::random(2, 23).observation(&device);
    let prefix = net.prefix(&obs).expect("prefix");
    assert_eq!(prefix.layout.len(), cfg.prefix_len());
    assert_eq!(prefix.tokens.dims(), [2, VIEWS * 256 + 6 + 1, 16]);
    assert_eq!(prefix.vision_tokens().dims(), [2, VIEWS * 256, 16]);
    let context = prefix.context();
    assert_eq!(context.dims(), [2, 32]);
    // Padded ids do not reach the pooled context.
    let mut changed = obs.clone();
    changed.language.ids =
        obs.language.ids.clone() + obs.language.padding.clone().int().mul_scalar(2);
    let after = net.prefix(&changed).expect("prefix").context();
    assert!(max_abs_diff(context, after) < 1e-6);
}

#[test]
fn the_state_embedding_moves_every_action_token_when_only_the_state_changes() {
    let device = Device::flex();
    let net = config(0).init(&device).expect("valid config");
    assert!(
        net.expert.has_state_embedding(),
        "state_to_actions is on by default"
    );
    let obs = Frames::random(2, 40).observation(&device);
    let mut moved = obs.clone();
    moved.state = obs.state.clone() + Tensor::<2>::ones([2, STATE], &device).mul_scalar(0.5);
    let cache = net.cache(&net.prefix(&obs).expect("prefix"));
    let other = net.cache(&net.prefix(&moved).expect("prefix"));
    let embedding = cache.state_embedding.clone().expect("state embedding");
    assert_eq!(embedding.dims(), [2, 1, 16]);
    // The prefix keys stay those of `obs`; only the embedding added to the action tokens comes
    // from the other state, so any change of the velocity comes through the new path.
    let mut hybrid = cache.clone();
    hybrid.state_embedding = other.state_embedding.clone();
    let f = flow(2, 41, &device);
    let velocity = |c| {
        net.velocity(c, f.noisy_actions(), f.t.clone())
            .expect("velocity")
            .velocity
    };
    let (base, changed) = (to_vec(velocity(&cache)), to_vec(velocity(&hybrid)));
    for (token, (x, y)) in base.chunks(ACTION).zip(changed.chunks(ACTION)).enumerate() {
        let diff = x
            .iter()
            .zip(y)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(
            diff > 1e-6,
            "action token {token} ignores the state embedding"
        );
    }
    // Without the embedding the same prefix keys give yet another velocity.
    let mut without = cache.clone();
    without.state_embedding = None;
    assert!(max_abs_diff(velocity(&without), velocity(&cache)) > 1e-6);
}

#[test]
fn without_state_to_actions_the_network_has_no_extra_parameters() {
    let device = Device::flex();
    let on = config(0);
    let mut off = config(0);
    off.policy.state_to_actions = false;
    let (net_on, net_off) = (
        on.init(&device).expect("valid config"),
        off.init(&device).expect("valid config"),
    );
    assert!(!net_off.expert.has_state_embedding());
    let d = 16;
    let mlp = (STATE * d + d) + (d * d + d);
    assert_eq!(
        burn::module::Module::num_params(&net_on) - burn::module::Module::num_params(&net_off),
        mlp
    );
    let obs = Frames::random(2, 42).observation(&device);
    let cache = net_off.cache(&net_off.prefix(&obs).expect("prefix"));
    assert!(cache.state_embedding.is_none());
    // The embedding is computed once per chunk: prefix FLOPs, not per-step FLOPs.
    assert_eq!(
        on.flops().prefix - off.flops().prefix,
        2 * (STATE * d + d * d) as u64
    );
    assert_eq!(on.flops().expert_step, off.flops().expert_step);
    // The state still reaches the expert through the prefix's state token.
    let mut moved = obs.clone();
    moved.state = obs.state.clone().mul_scalar(-1.0);
    let f = flow(2, 43, &device);
    let a = net_off.loss(&obs, &f).expect("loss").per_sample;
    let b = net_off.loss(&moved, &f).expect("loss").per_sample;
    assert!(max_abs_diff(a, b) > 1e-7);
}

#[test]
fn the_kernel_choice_survives_copies_and_takes_the_other_ops() {
    let device = Device::flex().autodiff();
    let net = config(1).init(&device).expect("valid config");
    assert_eq!(
        net.kernels(),
        Kernels::Fused,
        "a network is built on the fused kernels"
    );
    let decomposed = net.clone().with_kernels(Kernels::Decomposed);
    assert_eq!(decomposed.clone().kernels(), Kernels::Decomposed);
    assert_eq!(decomposed.valid().kernels(), Kernels::Decomposed);
    let policy =
        actgaze_policy::Policy::new(&decomposed, config(1), tokenizer(), identity_norm(), 1)
            .expect("fits");
    assert_eq!(policy.net().kernels(), Kernels::Decomposed);
    // The same weights through the other ops: equal within rounding, not bit for bit.
    let obs = Frames::random(2, 1).observation(&device);
    let f = flow(2, 2, &device);
    let fused = to_vec(net.loss(&obs, &f).expect("loss").per_sample);
    let reference = to_vec(decomposed.loss(&obs, &f).expect("loss").per_sample);
    for (a, b) in fused.iter().zip(&reference) {
        assert!((a - b).abs() <= 1e-5 * b.abs().max(1.0), "{a} vs {b}");
    }
    assert_ne!(fused, reference, "the decomposed network ran the fused ops");
}
