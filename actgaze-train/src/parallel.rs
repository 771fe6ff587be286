//! Micro-batched training steps (perception pretraining: [`mean_loss_grads`]; Stage I and the
//! base continuation: [`action_grads`]; Stage III and the joint ablation:
//! [`crate::stage3::refine_grads`], on the same machinery). A
//! batch is split into `shards` contiguous micro-batches; each one's forward and backward pass
//! runs on one of [`threads`] OS threads (micro-batch `i` on thread `i % threads`), and the
//! micro-batch gradients are then summed in shard order on the calling thread. Each shard's
//! loss is its mean scaled by `len / batch`, so the sum is the gradient of the full batch's mean
//! loss, up to float summation order; the order depends on `shards` only, so the numbers do not
//! depend on the thread count.
//!
//! Why micro-batches: on burn-flex a Stage I step at batch 16 took about 1.1 s whole and about
//! 0.68 s as eight micro-batches of two frames, with one thread as with two: the per-op tensors
//! are smaller (the ViT's attention probabilities `[frames * 3 * heads, 256, 256]` stay in
//! cache). Why OS threads: flex barely parallelizes ops of these sizes, so two micro-batches at
//! a time use the second core. Each micro-batch runs on its own copy of the parameters as new
//! autodiff leaves (`own_leaves`): micro-batches that shared the parameters' graph nodes
//! deadlocked inside burn's autodiff, as rayon tasks and as OS threads alike.

use std::sync::Mutex;

use actgaze_policy::{
    FlowSample, LanguageTokens, LossOutput, Observation, PolicyNet, TokenObservation,
};
use burn::module::{Module, ModuleMapper, Param};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;

use crate::error::Result;
use crate::grads::combine;

/// The `[start, start + len)` slice of an observation and its flow draw.
pub fn slice(
    obs: &Observation,
    flow: &FlowSample,
    start: usize,
    len: usize,
) -> (Observation, FlowSample) {
    (
        slice_observation(obs, start, len),
        slice_flow(flow, start, len),
    )
}

/// The `[start, start + len)` slice of an observation.
pub fn slice_observation(obs: &Observation, start: usize, len: usize) -> Observation {
    Observation {
        images: obs.images.clone().narrow(0, start, len),
        state: obs.state.clone().narrow(0, start, len),
        language: slice_language(&obs.language, start, len),
    }
}

/// The `[start, start + len)` slice of a batch's instruction tokens.
fn slice_language(language: &LanguageTokens, start: usize, len: usize) -> LanguageTokens {
    LanguageTokens {
        ids: language.ids.clone().narrow(0, start, len),
        padding: language.padding.clone().narrow(0, start, len),
    }
}

/// The `[start, start + len)` slice of a flow draw.
pub fn slice_flow(flow: &FlowSample, start: usize, len: usize) -> FlowSample {
    FlowSample {
        actions: flow.actions.clone().narrow(0, start, len),
        t: flow.t.clone().narrow(0, start, len),
        noise: flow.noise.clone().narrow(0, start, len),
    }
}

/// What a policy's training step reads: an [`Observation`] (the ViT encodes its images) or a
/// [`TokenObservation`] (vision tokens a frozen ViT made earlier, [`crate::token_cache`]).
pub trait StepInput: Clone + Sync {
    /// Frames `[start, start + len)`.
    fn part(&self, start: usize, len: usize) -> Self;
    /// `L_act` per sample and `alpha` of `net` on these frames.
    ///
    /// # Errors
    /// Policy shape errors.
    fn loss(&self, net: &PolicyNet, flow: &FlowSample) -> Result<LossOutput>;
}

impl StepInput for Observation {
    fn part(&self, start: usize, len: usize) -> Self {
        slice_observation(self, start, len)
    }

    fn loss(&self, net: &PolicyNet, flow: &FlowSample) -> Result<LossOutput> {
        Ok(net.loss(self, flow)?)
    }
}

impl StepInput for TokenObservation {
    fn part(&self, start: usize, len: usize) -> Self {
        TokenObservation {
            vision_tokens: self.vision_tokens.clone().narrow(0, start, len),
            state: self.state.clone().narrow(0, start, len),
            language: slice_language(&self.language, start, len),
        }
    }

    fn loss(&self, net: &PolicyNet, flow: &FlowSample) -> Result<LossOutput> {
        Ok(net.loss(self, flow)?)
    }
}

/// `(start, len)` of `shards` near-equal contiguous slices of `batch` (fewer when the batch is
/// smaller than `shards`).
pub fn bounds(batch: usize, shards: usize) -> Vec<(usize, usize)> {
    let n = shards.clamp(1, batch.max(1));
    (0..n)
        .map(|i| {
            let start = i * batch / n;
            (start, (i + 1) * batch / n - start)
        })
        .filter(|&(_, len)| len > 0)
        .collect()
}

/// The gradient of a batch-mean loss and its value, computed over `shards` micro-batches in
/// order: `part_loss(model, start, len)` is the mean loss of frames `start..start + len`,
/// evaluated on the micro-batch's own copy of `model`.
///
/// # Errors
/// Whatever `part_loss` returns.
pub fn mean_loss_grads<M: Module + Sync>(
    model: &M,
    batch: usize,
    shards: usize,
    part_loss: impl Fn(&M, usize, usize) -> Result<Tensor<1>> + Sync,
) -> Result<(GradientsParams, f32)> {
    let (grads, values) = mean_terms_grads(model, batch, shards, |m, start, len| {
        Ok(vec![(1.0, part_loss(m, start, len)?)])
    })?;
    Ok((grads, values[0]))
}

/// Like [`mean_loss_grads`] for a weighted sum of terms: `part_terms(model, start, len)`
/// returns each term's mean over frames `start..start + len` with its weight. The gradient is
/// that of the batch mean of `sum_i w_i term_i`; the values are the batch means of the
/// unweighted terms, in order.
///
/// # Errors
/// Whatever `part_terms` returns.
pub fn mean_terms_grads<M: Module + Sync>(
    model: &M,
    batch: usize,
    shards: usize,
    part_terms: impl Fn(&M, usize, usize) -> Result<Vec<(f32, Tensor<1>)>> + Sync,
) -> Result<(GradientsParams, Vec<f32>)> {
    let parts = bounds(batch, shards);
    let per_shard = run_parts(&parts, |start, len| {
        let local = own_leaves(model);
        let scale = len as f32 / batch as f32;
        let mut values = Vec::new();
        let mut loss: Option<Tensor<1>> = None;
        for (weight, term) in part_terms(&local, start, len)? {
            let term = term.mul_scalar(scale);
            values.push(term.clone().into_scalar_f32());
            let weighted = term.mul_scalar(weight);
            loss = Some(match loss {
                Some(l) => l + weighted,
                None => weighted,
            });
        }
        let grads = match loss {
            Some(l) => GradientsParams::from_grads(l.backward(), &local),
            None => GradientsParams::default(),
        };
        Ok((grads, values))
    })?;
    let mut total: Option<GradientsParams> = None;
    let mut values: Vec<f32> = Vec::new();
    for (g, v) in per_shard {
        if values.is_empty() {
            values = vec![0.0; v.len()];
        }
        for (acc, x) in values.iter_mut().zip(v) {
            *acc += x;
        }
        total = sum(model, total, g);
    }
    Ok((total.unwrap_or_default(), values))
}

/// The gradient of the batch-mean action loss and the loss value, computed over `shards`
/// micro-batches in order.
///
/// # Errors
/// Policy shape errors.
pub fn action_grads(
    net: &PolicyNet,
    obs: &impl StepInput,
    flow: &FlowSample,
    shards: usize,
) -> Result<(GradientsParams, f32)> {
    let batch = flow.batch_size();
    let whole = bounds(batch, shards).len() == 1;
    mean_loss_grads(net, batch, shards, |net, start, len| {
        let (o, f) = if whole {
            (obs.clone(), flow.clone())
        } else {
            (obs.part(start, len), slice_flow(flow, start, len))
        };
        Ok(o.loss(net, &f)?.mean())
    })
}

/// OS threads that run micro-batches at the same time: rayon's thread count (`--threads`).
pub fn threads() -> usize {
    rayon::current_num_threads().max(1)
}

/// `n` single-thread rayon pools, made the first time they are needed and kept for the process:
/// part thread `t` runs its parts inside pool `t`, so the kernels' own rayon calls (flex's matmul
/// and element-wise ops, the fused attention) stay on that thread instead of handing work to the
/// global pool, whose threads share the same cores with the part threads. On this 2-core machine
/// that made a quick Stage I step 0.80x as long (0.84x at the probe size). The numbers stay the
/// same: the kernels split their work by output element (gemm by output block, the fused ops by
/// batch and head), not along a sum, and a short quick run gave the same weights and metric
/// lines bit for bit.
fn part_pools(n: usize) -> Vec<&'static rayon::ThreadPool> {
    static POOLS: Mutex<Vec<&'static rayon::ThreadPool>> = Mutex::new(Vec::new());
    let mut pools = POOLS.lock().unwrap_or_else(|e| e.into_inner());
    while pools.len() < n {
        let i = pools.len();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .thread_name(move |_| format!("actgaze-part-{i}"))
            .build()
            .expect("a one-thread rayon pool");
        pools.push(Box::leak(Box::new(pool)));
    }
    pools[..n].to_vec()
}

/// Runs `step(start, len)` for every part, part `i` on thread `i % threads()`, and returns the
/// results in part order (the first error, in part order, if any failed).
pub(crate) fn run_parts<T: Send>(
    parts: &[(usize, usize)],
    step: impl Fn(usize, usize) -> Result<T> + Sync,
) -> Result<Vec<T>> {
    let n = threads().min(parts.len());
    if n <= 1 {
        return parts.iter().map(|&(s, l)| step(s, l)).collect();
    }
    let step = &step;
    let pools = &part_pools(n);
    let mut slots: Vec<Option<Result<T>>> = (0..parts.len()).map(|_| None).collect();
    std::thread::scope(|scope| {
        let handles: Vec<_> = (1..n)
            .map(|t| {
                scope.spawn(move || {
                    pools[t].install(|| {
                        (t..parts.len())
                            .step_by(n)
                            .map(|i| (i, step(parts[i].0, parts[i].1)))
                            .collect::<Vec<_>>()
                    })
                })
            })
            .collect();
        pools[0].install(|| {
            for i in (0..parts.len()).step_by(n) {
                slots[i] = Some(step(parts[i].0, parts[i].1));
            }
        });
        for h in handles {
            match h.join() {
                Ok(done) => {
                    for (i, r) in done {
                        slots[i] = Some(r);
                    }
                }
                Err(panic) => std::panic::resume_unwind(panic),
            }
        }
    });
    slots
        .into_iter()
        .map(|r| r.expect("every part ran"))
        .collect()
}

/// The network with every parameter a new autodiff leaf (same values, same `ParamId`s), so
/// that each micro-batch's graph is its own: burn 0.22's autodiff merges the graphs of ops
/// that share a tracked tensor, and a backward's graph cleanup on one thread then deadlocked
/// with a forward's graph merge on another (a lock-order inversion between its graph locator
/// and graph state locks, seen in gdb). Gradients are keyed by `ParamId`, so they apply to
/// `net` unchanged.
pub(crate) fn own_leaves<M: Module>(net: &M) -> M {
    struct OwnLeaves;
    impl ModuleMapper for OwnLeaves {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            param.map(|t| {
                let tracked = t.is_require_grad();
                let t = t.detach();
                if tracked { t.require_grad() } else { t }
            })
        }
    }
    net.clone().map(&mut OwnLeaves)
}

/// `acc + g`, in that order.
pub(crate) fn sum<M: Module>(
    net: &M,
    acc: Option<GradientsParams>,
    g: GradientsParams,
) -> Option<GradientsParams> {
    Some(match acc {
        None => g,
        Some(acc) => combine(net, acc, 1.0, g, 1.0),
    })
}

/// The value of a one-element tensor.
pub(crate) trait ScalarF32 {
    /// Reads the single `f32` back to the host.
    fn into_scalar_f32(self) -> f32;
}

impl ScalarF32 for Tensor<1> {
    fn into_scalar_f32(self) -> f32 {
        self.try_into_vec_as::<f32>().expect("f32 scalar")[0]
    }
}

#[cfg(test)]
mod tests {
    use super::{bounds, run_parts};

    #[test]
    fn bounds_cover_the_batch_in_order() {
        assert_eq!(bounds(16, 2), vec![(0, 8), (8, 8)]);
        assert_eq!(bounds(5, 2), vec![(0, 2), (2, 3)]);
        assert_eq!(bounds(3, 8), vec![(0, 1), (1, 1), (2, 1)]);
        assert_eq!(bounds(7, 1), vec![(0, 7)]);
    }

    #[test]
    fn parts_run_in_order_each_thread_in_a_pool_of_its_own() {
        // Two threads as on the 2-core machine: each part sees a one-thread pool (its kernels'
        // rayon calls stay on its thread), the parts run on two distinct threads, and the
        // results come back in part order.
        let two = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .expect("pool");
        let parts: Vec<(usize, usize)> = (0..6).map(|i| (i, 1)).collect();
        let out = two
            .install(|| {
                run_parts(&parts, |start, _| {
                    Ok((
                        start,
                        rayon::current_num_threads(),
                        std::thread::current().name().map(str::to_owned),
                    ))
                })
            })
            .expect("parts");
        assert_eq!(
            out.iter().map(|o| o.0).collect::<Vec<_>>(),
            (0..6).collect::<Vec<_>>()
        );
        assert!(out.iter().all(|o| o.1 == 1), "{out:?}");
        // Part i on thread i % 2.
        for (i, o) in out.iter().enumerate() {
            assert_eq!(
                o.2.as_deref(),
                Some(format!("actgaze-part-{}", i % 2).as_str())
            );
        }
        // Nested: inside a part, run_parts runs its own parts on the calling thread.
        let nested = two
            .install(|| run_parts(&parts[..2], |_, _| run_parts(&parts, |s, _| Ok(s))))
            .expect("nested");
        assert_eq!(nested, vec![(0..6).collect::<Vec<_>>(); 2]);
    }
}
