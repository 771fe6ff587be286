//! Stage II and III on real gradients of the model: planted relevance (a policy whose action
//! depends on one known block ranks that block first, and a gaze head trained on its relevance
//! puts its largest mass there), PCGrad's guarantees, and Stage III lowering the alignment loss.

use actgaze_core::config::{
    PolicyConfig, PositionInit, RelevanceEstimator, VisionConfig, VisionStem,
};
use actgaze_core::relevance_norm::RelevanceNorm;
use actgaze_core::{CandidateSet, MaskFill, MultiViewImage, Normalizer};
use actgaze_gaze::{
    GazeHead, GazeHeadConfig, GazeInput, GazeLossConfig, GazeLossInput, GazeTargets,
    SampledCandidates, alignment_loss,
};
use actgaze_policy::{
    FlowSample, Frame, Observation, PolicyNet, PolicyNetConfig, Tokenizer, build_observation,
};
use actgaze_train::grads::{combine, dot, scale};
use actgaze_train::pcgrad::{clone_grads, pcgrad, project_conflicting};
use actgaze_train::relevance::{
    EstimateOptions, InterventionSpec, VariantPath, estimate, estimate_with,
};
use actgaze_train::stage_loop::make_optimizer;
use actgaze_vision::init_seeded;
use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const SIDE: usize = 32;
const VIEWS: usize = 2;
/// The planted block: view 1, stride-2 candidate 27 (patch rows 6-7, columns 6-7).
const PLANTED_VIEW: usize = 1;
const PLANTED: usize = 27;

fn net_config() -> PolicyNetConfig {
    let vision = VisionConfig {
        d_model: 16,
        layers: 1,
        heads: 2,
        mlp_ratio: 2,
        // The network these tests were tuned on (before the conv stem and the state
        // embedding).
        stem: VisionStem::Linear,
        pos_embed: PositionInit::Random,
    };
    let policy = PolicyConfig {
        chunk: 2,
        execute_steps: 1,
        expert_d_model: 16,
        expert_layers: 1,
        expert_heads: 2,
        max_language_tokens: 2,
        inference_steps: 2,
        state_to_actions: false,
        ..PolicyConfig::default()
    };
    PolicyNetConfig::new(
        vision,
        policy,
        SIDE,
        VIEWS,
        1,
        1,
        Tokenizer::fit(&["go"], 2).vocab_size(),
    )
}

/// A frame of noise whose planted block carries a checkerboard of amplitude `a`, with `|a|` in
/// `[min_abs, 1]` and a random sign; the action is `a`. Training draws `|a|` from [0, 1], so the
/// policy learns that no checkerboard means 0; blurring the block erases the checkerboard, which
/// costs `a^2` of loss, so frames with a large `|a|` must rank the planted block first.
fn planted_frame(rng: &mut ChaCha8Rng, min_abs: f32) -> (MultiViewImage, f32) {
    let sign = if rng.random_bool(0.5) { 1.0f32 } else { -1.0 };
    let a = sign * (min_abs + (1.0 - min_abs) * rng.random_range(0.0f32..1.0));
    let mut data: Vec<f32> = (0..VIEWS * 3 * SIDE * SIDE)
        .map(|_| rng.random_range(0.0..1.0))
        .collect();
    let set = CandidateSet::new(2, 2).expect("valid");
    let (y0, x0, y1, x1) = set.as_slice()[PLANTED].pixels(SIDE / 16);
    for c in 0..3 {
        for y in y0..y1 {
            for x in x0..x1 {
                let sign = if (x + y) % 2 == 0 { 1.0 } else { -1.0 };
                data[((PLANTED_VIEW * 3 + c) * SIDE + y) * SIDE + x] = 0.5 + 0.45 * a * sign;
            }
        }
    }
    (
        MultiViewImage::from_vec(VIEWS, SIDE, data).expect("shape"),
        a,
    )
}

struct Batch {
    images: Vec<MultiViewImage>,
    obs: Observation,
    actions: Tensor<3>,
}

fn batch(n: usize, rng: &mut ChaCha8Rng, tokenizer: &Tokenizer, device: &Device) -> Batch {
    batch_min(n, 0.0, rng, tokenizer, device)
}

fn batch_min(
    n: usize,
    min_abs: f32,
    rng: &mut ChaCha8Rng,
    tokenizer: &Tokenizer,
    device: &Device,
) -> Batch {
    let frames: Vec<(MultiViewImage, f32)> = (0..n).map(|_| planted_frame(rng, min_abs)).collect();
    let state = [0.0f32];
    let host: Vec<Frame<'_>> = frames
        .iter()
        .map(|(img, _)| Frame {
            images: img,
            state: &state,
            instruction: "go",
        })
        .collect();
    let obs = build_observation(&host, tokenizer, &Normalizer::identity(1), device).expect("obs");
    let actions: Vec<f32> = frames.iter().flat_map(|(_, a)| [*a, *a]).collect();
    let actions = Tensor::from_data(TensorData::new(actions, [n, 2, 1]), device);
    Batch {
        images: frames.into_iter().map(|(i, _)| i).collect(),
        obs,
        actions,
    }
}

/// A policy trained until its action depends on the planted block.
fn trained_policy(tokenizer: &Tokenizer) -> PolicyNet {
    let device = Device::flex().autodiff();
    let cfg = net_config();
    let mut net = init_seeded(&device, 3, |d| cfg.init(d)).expect("init");
    let mut optim = make_optimizer(&actgaze_core::config::OptimConfig::default());
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for _ in 0..250 {
        let b = batch(16, &mut rng, tokenizer, &device);
        let flow = FlowSample::draw(b.actions, &cfg.policy, &mut rng).expect("flow");
        let loss = net.loss(&b.obs, &flow).expect("loss").per_sample.mean();
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(2e-3, net, grads);
    }
    net.valid()
}

/// A freshly initialized network (device seeded with `net_seed`), a batch of `n` planted
/// frames and its flow draw (from `rng_seed`).
fn net_and_batch(
    device: &Device,
    net_seed: u64,
    rng_seed: u64,
    n: usize,
) -> (PolicyNet, Batch, FlowSample, ChaCha8Rng) {
    let tokenizer = Tokenizer::fit(&["go"], 2);
    let cfg = net_config();
    let net = init_seeded(device, net_seed, |d| cfg.init(d)).expect("init");
    let mut rng = ChaCha8Rng::seed_from_u64(rng_seed);
    let b = batch(n, &mut rng, &tokenizer, device);
    let flow = FlowSample::draw(b.actions.clone(), &cfg.policy, &mut rng).expect("flow");
    (net, b, flow, rng)
}

/// A rayon pool of `threads` threads (the micro-batch thread count inside its `install`).
fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool")
}

fn spec(k: usize) -> InterventionSpec {
    InterventionSpec {
        candidates: CandidateSet::new(2, 2).expect("valid"),
        k,
        fill: MaskFill::Zero,
        sigma: (SIDE / 16) as f32,
        draws: 4,
        norm: RelevanceNorm::default(),
        estimator: RelevanceEstimator::LossDifference,
    }
}

#[test]
fn spliced_keys_give_the_full_prefix_relevance() {
    let (net, b, first, mut rng) = net_and_batch(&Device::flex(), 9, 12, 5);
    assert_eq!(VariantPath::for_net(&net), VariantPath::SplicedKeys);
    let second = FlowSample::draw(b.actions.clone(), &net_config().policy, &mut rng).expect("flow");
    let flows = vec![first, second];
    let run = |path| {
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        estimate_with(
            &net,
            &b.obs,
            &b.images,
            &flows,
            &spec(3),
            &mut rng,
            EstimateOptions {
                path,
                clean_tokens: None,
            },
        )
        .expect("relevance")
    };
    let (fast, full) = (run(VariantPath::SplicedKeys), run(VariantPath::FullPrefix));
    assert_eq!(fast.sampled, full.sampled);
    let close = |a: &[f32], e: &[f32]| {
        assert_eq!(a.len(), e.len());
        for (x, y) in a.iter().zip(e) {
            assert!((x - y).abs() <= 1e-6 + 1e-5 * y.abs(), "{x} vs {y}");
        }
    };
    close(&fast.clean_loss, &full.clean_loss);
    let flat = |r: &Vec<Vec<f32>>| r.iter().flatten().copied().collect::<Vec<_>>();
    close(&flat(&fast.r_view), &flat(&full.r_view));
    let flat3 = |r: &Vec<Vec<Vec<f32>>>| r.iter().flatten().flatten().copied().collect::<Vec<_>>();
    close(&flat3(&fast.r_block), &flat3(&full.r_block));
    assert!(
        flat3(&full.r_block).iter().any(|r| r.abs() > 1e-6),
        "blurred blocks change the loss"
    );
}

#[test]
fn planted_relevance_ranks_the_planted_block_first_and_the_gaze_head_learns_it() {
    let tokenizer = Tokenizer::fit(&["go"], 2);
    let policy = trained_policy(&tokenizer);
    let device = Device::flex();
    let cfg = net_config();
    let mut rng = ChaCha8Rng::seed_from_u64(11);

    // Exhaustive candidate set (K = 64): the planted block must have the largest response.
    let b = batch_min(6, 0.5, &mut rng, &tokenizer, &device);
    let flows: Vec<FlowSample> = (0..4)
        .map(|_| FlowSample::draw(b.actions.clone(), &cfg.policy, &mut rng).expect("flow"))
        .collect();
    let first = assert_loss_difference_ranks_the_planted_block(&policy, &b, &flows, &mut rng);
    assert_prediction_change_ranks_the_planted_block(&policy, &b, &flows);

    let head = train_gaze_head(&policy, &tokenizer, &mut rng, &device);
    // On fresh frames, the head's largest 2x2-block mass lies on the planted block.
    let g = gaze_on_fresh_frames(&head, &policy, &tokenizer, &mut rng, &device);
    let hits = g
        .chunks(VIEWS * 256)
        .filter(|frame| best_block(frame) == (PLANTED_VIEW, PLANTED))
        .count();
    let mean: Vec<f32> = (0..VIEWS * 256)
        .map(|p| g.chunks(VIEWS * 256).map(|f| f[p]).sum::<f32>() / 8.0)
        .collect();
    eprintln!("planted: ranked first in {first} of 6 frames; gaze head on it in {hits} of 8");
    assert_eq!(
        best_block(&mean),
        (PLANTED_VIEW, PLANTED),
        "the mean gaze map's largest block"
    );
    assert!(
        hits >= 6,
        "the gaze head's largest block is the planted one in {hits} of 8 frames"
    );
}

/// The loss-difference estimate with every block sampled (K = 64, drawn from `rng`): the
/// planted block is among the top three of 64 in every frame and first in at least 4 of 6,
/// and masking its view costs more than masking the other. Returns how often it ranked first.
fn assert_loss_difference_ranks_the_planted_block(
    policy: &PolicyNet,
    b: &Batch,
    flows: &[FlowSample],
    rng: &mut ChaCha8Rng,
) -> usize {
    let rel = estimate(policy, &b.obs, &b.images, flows, &spec(64), rng).expect("relevance");
    let mut first = 0;
    for (f, views) in rel.r_block.iter().enumerate() {
        let ids = &rel.sampled[f][PLANTED_VIEW];
        let planted = ids
            .iter()
            .position(|&c| c == PLANTED)
            .expect("K = 64 samples every block");
        let r = &views[PLANTED_VIEW];
        let rank = r.iter().filter(|&&x| x > r[planted]).count();
        // Always among the top three of 64 blocks, and usually the first.
        assert!(rank < 3, "frame {f}: the planted block ranks {rank}");
        if rank == 0 {
            first += 1;
        }
    }
    // On average, masking the view that holds the evidence hurts more than masking the other.
    let mean = |v: usize| rel.r_view.iter().map(|r| r[v]).sum::<f32>() / rel.r_view.len() as f32;
    assert!(
        mean(PLANTED_VIEW) > mean(0),
        "camera responses {:?}",
        rel.r_view
    );
    assert!(
        first >= 4,
        "the planted block ranked first in {first} of 6 frames"
    );
    first
}

/// The prediction-change estimator on the same frames and draws: never negative, and the
/// planted block again among the top three of 64.
fn assert_prediction_change_ranks_the_planted_block(
    policy: &PolicyNet,
    b: &Batch,
    flows: &[FlowSample],
) {
    let pc = InterventionSpec {
        estimator: RelevanceEstimator::PredictionChange,
        ..spec(64)
    };
    // (Its own candidate stream, so the head's training below sees the same draws.)
    let mut pc_rng = ChaCha8Rng::seed_from_u64(12);
    let rel = estimate(policy, &b.obs, &b.images, flows, &pc, &mut pc_rng).expect("relevance");
    for (f, views) in rel.r_block.iter().enumerate() {
        let r = &views[PLANTED_VIEW];
        assert!(r.iter().all(|&x| x >= 0.0), "frame {f}: {r:?}");
        let planted = rel.sampled[f][PLANTED_VIEW]
            .iter()
            .position(|&c| c == PLANTED)
            .expect("K = 64 samples every block");
        let rank = r.iter().filter(|&&x| x > r[planted]).count();
        assert!(
            rank < 3,
            "frame {f}: the planted block ranks {rank} by prediction change"
        );
    }
}

/// Stage II on the policy's relevance targets with K = 16 sampled candidates per view (the
/// paper's K = 2 samples the planted block too rarely for a test of seconds): 200 steps on
/// fresh batches drawn from `rng`. Returns the head on the inference device.
fn train_gaze_head(
    policy: &PolicyNet,
    tokenizer: &Tokenizer,
    rng: &mut ChaCha8Rng,
    device: &Device,
) -> GazeHead {
    let cfg = net_config();
    let ad = Device::flex().autodiff();
    let head_cfg = GazeHeadConfig::new(16, 32, VIEWS)
        .with_hidden(32)
        .with_hidden_layers(1);
    let mut head = init_seeded(&ad, 5, |d| head_cfg.init(d)).expect("head");
    let mut optim = make_optimizer(&actgaze_core::config::OptimConfig::default());
    let loss_fn = GazeLossConfig::new().init().expect("loss");
    let spec2 = spec(16);
    for _ in 0..200 {
        let b = batch(8, rng, tokenizer, device);
        let flow = FlowSample::draw(b.actions.clone(), &cfg.policy, rng).expect("flow");
        let rel = estimate(policy, &b.obs, &b.images, &[flow], &spec2, rng).expect("relevance");
        let context = policy
            .prefix_from_tokens(&b.obs.with_tokens(rel.clean_tokens.clone()))
            .expect("prefix")
            .context();
        let out = head
            .forward(GazeInput::new(
                rel.clean_tokens.clone().to_device(&ad),
                context.to_device(&ad),
            ))
            .expect("head");
        let cands = SampledCandidates::new(&spec2.candidates, &rel.sampled).expect("candidates");
        let targets = GazeTargets::new(
            8,
            VIEWS,
            spec2.k,
            rel.q.iter().flatten().flatten().copied().collect(),
            rel.w.iter().flatten().copied().collect(),
        )
        .expect("targets");
        let loss = loss_fn
            .forward(GazeLossInput::new(out.logits, &cands, &targets).expect("input"))
            .expect("loss")
            .loss;
        let grads = GradientsParams::from_grads(loss.backward(), &head);
        head = optim.step(3e-3, head, grads);
    }
    head.valid()
}

/// The head's gaze maps (`g_hat`, `[8, VIEWS * 256]` flattened) on a fresh batch of 8 frames
/// drawn from `rng`.
fn gaze_on_fresh_frames(
    head: &GazeHead,
    policy: &PolicyNet,
    tokenizer: &Tokenizer,
    rng: &mut ChaCha8Rng,
    device: &Device,
) -> Vec<f32> {
    let b = batch(8, rng, tokenizer, device);
    let tokens = policy.encode_vision(b.obs.images.clone()).expect("tokens");
    let context = policy
        .prefix_from_tokens(&b.obs.with_tokens(tokens.clone()))
        .expect("prefix")
        .context();
    let g = head
        .forward(GazeInput::new(tokens, context))
        .expect("head")
        .g_hat;
    g.try_into_vec_as::<f32>().expect("f32")
}

/// The (view, stride-2 candidate) whose 2x2 block holds the most of one frame's gaze `map`.
fn best_block(map: &[f32]) -> (usize, usize) {
    let set = CandidateSet::new(2, 2).expect("valid");
    let mass =
        |v: usize, c: usize| -> f32 { set.as_slice()[c].patches().map(|p| map[v * 256 + p]).sum() };
    (0..VIEWS)
        .flat_map(|v| (0..set.len()).map(move |c| (v, c)))
        .max_by(|a, b| mass(a.0, a.1).total_cmp(&mass(b.0, b.1)))
        .expect("candidates")
}

fn gradients(
    net: &PolicyNet,
    b: &Batch,
    flow: &FlowSample,
    target: &Tensor<2>,
) -> (GradientsParams, GradientsParams) {
    let act = net.loss(&b.obs, flow).expect("loss").per_sample.mean();
    let g_act = GradientsParams::from_grads(act.backward(), net);
    let out = net.loss(&b.obs, flow).expect("loss");
    let align = alignment_loss(out.alpha, target.clone())
        .expect("align")
        .mean();
    let g_align = GradientsParams::from_grads(align.backward(), net);
    (g_act, g_align)
}

#[test]
fn pcgrad_removes_conflicts_on_real_gradients_and_leaves_agreement_alone() {
    let device = Device::flex().autodiff();
    let tokenizer = Tokenizer::fit(&["go"], 2);
    let cfg = net_config();
    let net = init_seeded(&device, 8, |d| cfg.init(d)).expect("init");
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let b = batch(4, &mut rng, &tokenizer, &device);
    let flow = FlowSample::draw(b.actions.clone(), &cfg.policy, &mut rng).expect("flow");
    let mut target = vec![0.0f32; 4 * VIEWS * 256];
    for f in 0..4 {
        target[f * VIEWS * 256 + 300] = 1.0;
    }
    let target = Tensor::from_data(TensorData::new(target, [4, VIEWS * 256]), &device);
    let (g_act, g_align) = gradients(&net, &b, &flow, &target);

    // A conflicting pair built from the real gradients: g_2 = g_align - 2 g_act.
    let g_2 = combine(
        &net,
        clone_grads(&net, &g_align),
        1.0,
        clone_grads(&net, &g_act),
        -2.0,
    );
    assert!(dot(&net, &g_act, &g_2) < 0.0, "the pair must conflict");
    let p1 = project_conflicting(&net, clone_grads(&net, &g_act), &g_2);
    let p2 = project_conflicting(&net, clone_grads(&net, &g_2), &g_act);
    let scale = dot(&net, &g_act, &g_act).sqrt() * dot(&net, &g_2, &g_2).sqrt();
    assert!(
        dot(&net, &p1, &g_2) >= -1e-4 * scale,
        "{}",
        dot(&net, &p1, &g_2)
    );
    assert!(
        dot(&net, &p2, &g_act) >= -1e-4 * scale,
        "{}",
        dot(&net, &p2, &g_act)
    );
    // The combined update is the sum of the two projections.
    let (sum, stats) = pcgrad(&net, clone_grads(&net, &g_act), clone_grads(&net, &g_2));
    assert!(stats.projected && stats.cosine() < 0.0);
    let both = combine(&net, p1, 1.0, p2, 1.0);
    let diff = combine(&net, clone_grads(&net, &sum), 1.0, both, -1.0);
    let size = dot(&net, &g_act, &g_act).sqrt() + dot(&net, &g_2, &g_2).sqrt();
    assert!(
        dot(&net, &diff, &diff).sqrt() <= 1e-5 * size,
        "{}",
        dot(&net, &diff, &diff).sqrt() / size
    );

    // An agreeing pair (g_2 = g_act + 0.1 g_align): nothing is projected, the sum is plain.
    let agree = combine(
        &net,
        clone_grads(&net, &g_act),
        1.0,
        clone_grads(&net, &g_align),
        0.1,
    );
    assert!(dot(&net, &g_act, &agree) > 0.0);
    let unchanged = project_conflicting(&net, clone_grads(&net, &g_act), &agree);
    let d = combine(&net, unchanged, 1.0, clone_grads(&net, &g_act), -1.0);
    assert_eq!(dot(&net, &d, &d), 0.0);
    let (sum, stats) = pcgrad(&net, clone_grads(&net, &g_act), clone_grads(&net, &agree));
    assert!(!stats.projected);
    let plain = combine(&net, g_act, 1.0, agree, 1.0);
    let d = combine(&net, sum, 1.0, plain, -1.0);
    assert_eq!(dot(&net, &d, &d), 0.0);
}

#[test]
fn refinement_steps_lower_the_alignment_loss() {
    let device = Device::flex().autodiff();
    let tokenizer = Tokenizer::fit(&["go"], 2);
    let cfg = net_config();
    let mut net = init_seeded(&device, 12, |d| cfg.init(d)).expect("init");
    let mut optim = make_optimizer(&actgaze_core::config::OptimConfig::default());
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    // A fixed gaze target concentrated on the planted block.
    let set = CandidateSet::new(2, 2).expect("valid");
    let mut g = vec![0.0f32; VIEWS * 256];
    for p in set.as_slice()[PLANTED].patches() {
        g[PLANTED_VIEW * 256 + p] = 0.25;
    }
    let b = batch(8, &mut rng, &tokenizer, &device);
    let target = Tensor::<1>::from_data(TensorData::new(g, [VIEWS * 256]), &device)
        .reshape([1, VIEWS * 256])
        .repeat_dim(0, 8);
    let flow = FlowSample::draw(b.actions.clone(), &cfg.policy, &mut rng).expect("flow");
    let align_value = |net: &PolicyNet| -> f32 {
        let out = net.valid().loss(&b.obs.clone(), &flow).expect("loss");
        let _ = out.per_sample;
        let out = net.loss(&b.obs, &flow).expect("loss");
        alignment_loss(out.alpha, target.clone())
            .expect("align")
            .mean()
            .try_into_vec_as::<f32>()
            .expect("f32")[0]
    };
    let before = align_value(&net);
    for _ in 0..60 {
        let (g_act, g_align) = gradients(&net, &b, &flow, &target);
        let (grads, _) = pcgrad(&net, g_act, g_align);
        net = optim.step(1e-2, net, grads);
    }
    let after = align_value(&net);
    assert!(after < 0.9 * before, "alignment loss {before} -> {after}");
}

/// The data-parallel step ([`actgaze_train::parallel::action_grads`]) gives the full batch's
/// mean loss and its gradient, whatever the number of shards (up to float summation order).
#[test]
fn sharded_gradients_equal_the_full_batch_gradient() {
    let tokenizer = Tokenizer::fit(&["go"], 2);
    let device = Device::flex().autodiff();
    let cfg = net_config();
    let net = init_seeded(&device, 11, |d| cfg.init(d)).expect("init");
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let b = batch(7, &mut rng, &tokenizer, &device);
    let flow = FlowSample::draw(b.actions, &cfg.policy, &mut rng).expect("flow");
    // The straightforward path: one backward of the batch mean.
    let loss = net.loss(&b.obs, &flow).expect("loss").mean();
    let value = loss.clone().try_into_vec_as::<f32>().expect("f32")[0];
    let full = GradientsParams::from_grads(loss.backward(), &net);
    let norm = dot(&net, &full, &full);
    assert!(norm > 0.0);
    for shards in [1, 2, 3, 7, 16] {
        let (g, v) =
            actgaze_train::parallel::action_grads(&net, &b.obs, &flow, shards).expect("grads");
        assert!(
            (v - value).abs() <= 1e-5 * value.abs().max(1.0),
            "{shards} shards: loss {v} against {value}"
        );
        let diff = combine(
            &net,
            clone_grads(&net, &g),
            1.0,
            clone_grads(&net, &full),
            -1.0,
        );
        let rel = (dot(&net, &diff, &diff) / norm).sqrt();
        assert!(rel < 1e-4, "{shards} shards: relative gradient error {rel}");
    }
}

/// The micro-batched Stage III gradient ([`actgaze_train::parallel::refine_grads`]) equals the
/// straightforward whole-batch one: the plain sum's gradient, and PCGrad of the two terms'
/// whole-batch gradients (the projection must see batch gradients, not per-shard ones).
#[test]
fn sharded_refinement_gradients_equal_the_full_batch_ones() {
    let n = 7;
    let device = Device::flex().autodiff();
    let (net, b, flow, mut rng) = net_and_batch(&device, 14, 15, n);
    // A target per frame: mass on a few random patches.
    let mut g = vec![0.0f32; n * VIEWS * 256];
    for f in 0..n {
        for _ in 0..4 {
            g[f * VIEWS * 256 + rng.random_range(0..VIEWS * 256)] += 0.25;
        }
    }
    let target = Tensor::<1>::from_data(TensorData::new(g, [n * VIEWS * 256]), &device)
        .reshape([n, VIEWS * 256]);
    // lambda's sign is chosen so that the two terms conflict and PCGrad projects.
    let (g_act, g_align) = gradients(&net, &b, &flow, &target);
    let lambda = if dot(&net, &g_act, &g_align) < 0.0 {
        50.0
    } else {
        -50.0
    };
    let g_align = scale(&net, g_align, lambda);
    let plain = combine(
        &net,
        clone_grads(&net, &g_act),
        1.0,
        clone_grads(&net, &g_align),
        1.0,
    );
    let (projected, stats) = pcgrad(&net, g_act, g_align);
    assert!(stats.projected && stats.cosine() < 0.0);
    let act = net.loss(&b.obs, &flow).expect("loss").per_sample.mean();
    let act = act.try_into_vec_as::<f32>().expect("f32")[0];
    for (use_pcgrad, expected) in [(false, &plain), (true, &projected)] {
        let norm = dot(&net, expected, expected);
        assert!(norm > 0.0);
        for shards in [1, 2, 3, 7] {
            let s = actgaze_train::stage3::refine_grads(
                &net,
                &b.obs,
                &flow,
                target.clone(),
                lambda,
                use_pcgrad,
                shards,
            )
            .expect("grads");
            assert!(
                (s.act - act).abs() <= 1e-5 * act.abs().max(1.0),
                "{shards} shards: L_act {} against {act}",
                s.act
            );
            // `align` is `lambda * L_align`, and lambda may be negative here.
            assert!(s.align / lambda > 0.0, "L_align {}", s.align / lambda);
            if use_pcgrad {
                let c = s.cosine.expect("PCGrad reports the cosine");
                assert!(
                    (c - stats.cosine()).abs() < 1e-4,
                    "{c} vs {}",
                    stats.cosine()
                );
            } else {
                assert!(s.cosine.is_none());
            }
            let diff = combine(
                &net,
                clone_grads(&net, &s.grads),
                1.0,
                clone_grads(&net, expected),
                -1.0,
            );
            let rel = (dot(&net, &diff, &diff) / norm).sqrt();
            assert!(
                rel < 1e-4,
                "pcgrad {use_pcgrad}, {shards} shards: relative gradient error {rel}"
            );
        }
    }
}

/// Micro-batches run on several OS threads at once, but their gradients are summed in shard
/// order, so the numbers are bit-identical with one thread and with two.
#[test]
fn micro_batch_gradients_do_not_depend_on_the_thread_count() {
    let n = 6;
    let device = Device::flex().autodiff();
    let (net, b, flow, _) = net_and_batch(&device, 16, 17, n);
    let target = Tensor::<2>::ones([n, VIEWS * 256], &device).div_scalar((VIEWS * 256) as f32);
    let (one, two) = (pool(1), pool(2));
    let exact = |a: &GradientsParams, e: &GradientsParams| {
        let d = combine(&net, clone_grads(&net, a), 1.0, clone_grads(&net, e), -1.0);
        assert_eq!(
            dot(&net, &d, &d),
            0.0,
            "gradients differ between thread counts"
        );
    };
    for shards in [3, 6] {
        assert_eq!(two.install(actgaze_train::parallel::threads), 2);
        let run = |pool: &rayon::ThreadPool| {
            pool.install(|| {
                actgaze_train::parallel::action_grads(&net, &b.obs, &flow, shards).expect("grads")
            })
        };
        let ((g1, v1), (g2, v2)) = (run(&one), run(&two));
        assert_eq!(v1, v2);
        exact(&g1, &g2);
        let refine = |pool: &rayon::ThreadPool| {
            pool.install(|| {
                actgaze_train::stage3::refine_grads(
                    &net,
                    &b.obs,
                    &flow,
                    target.clone(),
                    2.0,
                    true,
                    shards,
                )
                .expect("grads")
            })
        };
        let (s1, s2) = (refine(&one), refine(&two));
        assert_eq!((s1.act, s1.align), (s2.act, s2.align));
        assert_eq!(s1.cosine, s2.cosine);
        exact(&s1.grads, &s2.grads);
    }
}

/// The relevance estimate runs its frames in fixed chunks on separate threads: the numbers are
/// bit-identical with one thread and two, and each frame's responses are those of the frame
/// estimated alone (to float rounding).
#[test]
fn relevance_chunks_do_not_depend_on_the_thread_count_or_on_the_other_frames() {
    let (net, b, flow, _) = net_and_batch(&Device::flex(), 18, 19, 5);
    let run = |threads| {
        pool(threads).install(|| {
            let mut rng = ChaCha8Rng::seed_from_u64(20);
            estimate(
                &net,
                &b.obs,
                &b.images,
                std::slice::from_ref(&flow),
                &spec(2),
                &mut rng,
            )
            .expect("relevance")
        })
    };
    let (one, two) = (run(1), run(2));
    assert_eq!(one.clean_loss, two.clean_loss);
    assert_eq!(one.r_view, two.r_view);
    assert_eq!(one.r_block, two.r_block);
    // Frame 4 alone. Its camera responses do not depend on the sampled candidates.
    let alone = actgaze_train::parallel::slice(&b.obs, &flow, 4, 1);
    let single = estimate(
        &net,
        &alone.0,
        &b.images[4..],
        &[alone.1],
        &spec(2),
        &mut ChaCha8Rng::seed_from_u64(21),
    )
    .expect("relevance");
    assert!((single.clean_loss[0] - one.clean_loss[4]).abs() < 1e-5);
    for (x, y) in single.r_view[0].iter().zip(&one.r_view[4]) {
        assert!((x - y).abs() < 1e-5, "{x} vs {y}");
    }
}
