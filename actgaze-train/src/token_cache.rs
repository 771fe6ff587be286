//! The vision tokens of a frozen ViT, encoded once per frame and reused by every later step
//! that draws the frame (`[stage1] vision_cache_mib`).
//!
//! With `stage1.freeze_vision` on, no gradient reaches the ViT in Stage I, the base
//! continuation or Stage III, so the tokens it makes of a demonstration frame are the same at
//! every step of the stage. A step then needs only the prefix's language and state embeddings
//! and the action expert: the cache encodes each frame the first time a batch draws it (on the
//! inference device, one frame per ViT call, the missing frames spread over the threads),
//! keeps its `[views * 256, d_vision]` tokens as `f32` on the host, and hands a batch its
//! tokens as a constant tensor. Over Stage I's 6,000 steps of 16 frames at the quick preset
//! (3,000-3,700 frames per task) a frame is drawn about 30 times, so the ViT runs about a
//! thirtieth as often, and never under autodiff.
//!
//! A frame is encoded alone, so its tokens depend only on the frame and the frozen weights:
//! not on which step first drew it, the thread count, or where an interrupted run resumed.
//!
//! One cache serves the whole run ([`TokenCache::shared`]): it is keyed by a fingerprint of the
//! ViT's weights, and every later stage whose network has the same ViT (the base
//! continuation, Stage II's frozen policy, Stage III and its `g_hat`) reads the tokens Stage I
//! encoded instead of encoding the frames again. A network with another ViT starts a new cache.
//! On burn-flex the ViT's tokens of a frame do not depend on the batch it is encoded in (on this
//! machine they are the same to the bit at batch 1, 2, 4, 8 and 16), so reading them from the
//! cache gives the numbers that encoding the batch gives.

use std::collections::HashMap;
use std::hash::Hasher;
use std::sync::{Arc, Mutex};

use actgaze_core::PATCHES_PER_VIEW;
use actgaze_policy::PolicyNet;
use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor, TensorData};

use crate::context::TrainContext;
use crate::data::{DemoData, FrameRef};
use crate::error::Result;
use crate::parallel::run_parts;

/// Host copies of a frozen ViT's tokens, one entry per frame.
#[derive(Debug)]
pub struct TokenCache {
    /// [`vit_fingerprint`] of the ViT that made the tokens.
    fingerprint: u64,
    /// `views * 256`.
    tokens: usize,
    /// `d_vision`.
    width: usize,
    slots: HashMap<FrameRef, Vec<f32>>,
}

/// A cache shared by the stages of a run.
pub type SharedTokenCache = Arc<Mutex<TokenCache>>;

/// Hashes every float parameter of a module, bit for bit, in visiting order.
struct Fingerprint(std::collections::hash_map::DefaultHasher);

impl ModuleVisitor for Fingerprint {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let value = param.val();
        for d in value.dims() {
            self.0.write_usize(d);
        }
        for v in value
            .into_data()
            .try_into_vec::<f32>()
            .expect("f32 parameters")
        {
            self.0.write_u32(v.to_bits());
        }
    }
}

/// A hash of `net`'s ViT weights (shapes and bits): two networks with the same fingerprint
/// make the same tokens of a frame.
pub fn vit_fingerprint(net: &PolicyNet) -> u64 {
    let mut f = Fingerprint(std::collections::hash_map::DefaultHasher::new());
    net.prefix.vit.visit(&mut f);
    f.0.finish()
}

impl TokenCache {
    /// The run's cache for the ViT of `net` (any device), or `None` when the ViT trains
    /// (`stage1.freeze_vision` off), the budget `stage1.vision_cache_mib` is 0, or every frame of
    /// the dataset would not fit in it (then the stage encodes the images at every step, as
    /// without a cache). The cache `ctx` holds is handed out again when its ViT is `net`'s
    /// (same [`vit_fingerprint`]), else replaced by an empty one. With `verbose`, says which.
    pub fn shared(
        ctx: &mut TrainContext,
        net: &PolicyNet,
        verbose: bool,
    ) -> Option<SharedTokenCache> {
        let cfg = &ctx.cfg.stage1;
        if !cfg.freeze_vision || cfg.vision_cache_mib == 0 {
            return None;
        }
        let config = ctx.policy_config();
        let tokens = config.views * PATCHES_PER_VIEW;
        let width = config.vision.d_model;
        let frames = ctx.data.train_frames().len() + ctx.data.val_frames().len();
        let mib = (frames * tokens * width * 4) as f64 / (1024.0 * 1024.0);
        if mib > cfg.vision_cache_mib as f64 {
            if verbose {
                tracing::info!(
                    "vision tokens: not cached ({frames} frames would take {mib:.0} MiB, over \
                     stage1.vision_cache_mib = {}); the frozen ViT runs at every step",
                    cfg.vision_cache_mib
                );
            }
            return None;
        }
        let fingerprint = vit_fingerprint(net);
        if let Some(cache) = &ctx.vision_tokens {
            let held = lock(cache);
            if held.fingerprint == fingerprint {
                if verbose {
                    tracing::info!(
                        "vision tokens: the same frozen ViT as before, {} frames already cached",
                        held.len()
                    );
                }
                return Some(Arc::clone(cache));
            }
        }
        if verbose {
            tracing::info!(
                "vision tokens: the frozen ViT's tokens are cached per frame (at most {mib:.0} \
                 MiB for {frames} frames)"
            );
        }
        let cache = Arc::new(Mutex::new(TokenCache {
            fingerprint,
            tokens,
            width,
            slots: HashMap::new(),
        }));
        ctx.vision_tokens = Some(Arc::clone(&cache));
        Some(cache)
    }

    /// Whether `net`'s ViT is the one that made these tokens.
    pub fn made_by(&self, net: &PolicyNet) -> bool {
        self.fingerprint == vit_fingerprint(net)
    }

    /// Frames encoded so far.
    pub fn len(&self) -> usize {
        self.slots.len()
    }

    /// Whether no frame is encoded yet.
    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// The vision tokens `[frames.len(), views * 256, d_vision]` of `frames`, a constant on
    /// `device`. Frames not cached yet are encoded first by `encoder` (a network on the
    /// inference device; `encoder()` is called only when some frame is missing).
    ///
    /// # Errors
    /// Frame decoding and ViT errors.
    pub fn tokens(
        &mut self,
        data: &DemoData,
        encoder: impl FnOnce() -> PolicyNet,
        inference: &Device,
        frames: &[FrameRef],
        device: &Device,
    ) -> Result<Tensor<3>> {
        let mut missing: Vec<FrameRef> = Vec::new();
        for f in frames {
            if !self.slots.contains_key(f) && !missing.contains(f) {
                missing.push(*f);
            }
        }
        if !missing.is_empty() {
            let net = encoder();
            // One frame per ViT call (the module docs say why).
            let parts: Vec<(usize, usize)> = (0..missing.len()).map(|i| (i, 1)).collect();
            let encoded = run_parts(&parts, |start, len| {
                let chunk = &missing[start..start + len];
                let images = data.batch(chunk, inference)?.obs.images;
                let tokens = net.encode_vision(images)?;
                Ok(tokens
                    .into_data()
                    .try_into_vec::<f32>()
                    .expect("f32 tokens"))
            })?;
            let per = self.tokens * self.width;
            for (&(start, len), values) in parts.iter().zip(encoded) {
                debug_assert_eq!(values.len(), len * per, "tokens of a chunk");
                for (f, v) in missing[start..start + len]
                    .iter()
                    .zip(values.chunks_exact(per))
                {
                    self.slots.insert(*f, v.to_vec());
                }
            }
        }
        let mut out = Vec::with_capacity(frames.len() * self.tokens * self.width);
        for f in frames {
            out.extend_from_slice(&self.slots[f]);
        }
        Ok(Tensor::from_data(
            TensorData::new(out, [frames.len(), self.tokens, self.width]),
            device,
        ))
    }
}

/// The cache, whichever thread poisoned it (a panic there has already failed the run).
pub fn lock(cache: &Mutex<TokenCache>) -> std::sync::MutexGuard<'_, TokenCache> {
    cache.lock().unwrap_or_else(|e| e.into_inner())
}
