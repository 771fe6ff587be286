//! The stateful [`Policy`] (lerobot style), separate from the network: per-environment action
//! queues, replanning every `execute_steps` actions, state normalization before and action
//! denormalization after the network, with the statistics saved in the checkpoint.

use std::collections::VecDeque;
use std::path::Path;

use actgaze_core::NormStats;
use actgaze_core::config::{ABSOLUTE_DIMS, ActionSpace};
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::checkpoint::{CheckpointContents, check_contents, load_checkpoint, save_checkpoint};
use crate::config::PolicyNetConfig;
use crate::error::{PolicyError, Result};
use crate::flow::sample_noise;
use crate::model::PolicyNet;
use crate::observation::{Frame, build_observation};
use crate::tokenizer::Tokenizer;

/// One planned chunk per frame, denormalized.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkPrediction {
    /// `actions[frame][step]` is an `[action_dim]` action in robot units (`chunk` steps), in the
    /// network's `policy.action_space` (relative targets are relative to the frame's state).
    pub actions: Vec<Vec<Vec<f32>>>,
    /// `alpha[frame]` is the `[views * 256]` attention map averaged over the denoising steps.
    pub alpha: Vec<Vec<f32>>,
}

/// Per-environment action queues (lerobot's `select_action` queue): whenever an environment's
/// queue is empty a chunk is planned for it, and the first `execute_steps` actions of the chunk
/// are queued; every call pops one action per environment. [`Policy`] plans with its network;
/// a test can plan with an oracle through the same queue.
#[derive(Debug, Clone)]
pub struct ActionQueue {
    queues: Vec<VecDeque<Vec<f32>>>,
    execute_steps: usize,
}

impl ActionQueue {
    /// Empty queues that keep `execute_steps` (>= 1) actions of every planned chunk.
    pub fn new(execute_steps: usize) -> Self {
        ActionQueue {
            queues: Vec::new(),
            execute_steps: execute_steps.max(1),
        }
    }

    /// Forgets every environment (call at the start of each episode batch).
    pub fn clear(&mut self) {
        self.queues.clear();
    }

    /// Clears one environment's queue (its episode restarted).
    pub fn clear_env(&mut self, env: usize) {
        if let Some(q) = self.queues.get_mut(env) {
            q.clear();
        }
    }

    /// The next action of each of `envs` environments. `plan` is called once, with the
    /// environments whose queues are empty (in order), and returns one chunk per environment
    /// (`chunk[step]` an action), of which the first `execute_steps` steps are queued.
    ///
    /// # Errors
    /// [`PolicyError::Shape`] when `envs` changes without [`ActionQueue::clear`] or `plan`
    /// returns the wrong number of chunks or an empty chunk; `plan`'s own errors.
    pub fn next(
        &mut self,
        envs: usize,
        plan: impl FnOnce(&[usize]) -> Result<Vec<Vec<Vec<f32>>>>,
    ) -> Result<Vec<Vec<f32>>> {
        if self.queues.is_empty() {
            self.queues = vec![VecDeque::new(); envs];
        }
        if envs != self.queues.len() {
            return Err(PolicyError::shape(
                "frames",
                format!(
                    "{} environments (call reset to change the count)",
                    self.queues.len()
                ),
                envs,
            ));
        }
        let empty: Vec<usize> = (0..envs).filter(|&i| self.queues[i].is_empty()).collect();
        if !empty.is_empty() {
            let chunks = plan(&empty)?;
            if chunks.len() != empty.len() || chunks.iter().any(Vec::is_empty) {
                return Err(PolicyError::shape(
                    "planned chunks",
                    format!("{} non-empty chunks", empty.len()),
                    chunks.len(),
                ));
            }
            for (&env, chunk) in empty.iter().zip(chunks) {
                self.queues[env].extend(chunk.into_iter().take(self.execute_steps));
            }
        }
        Ok(self
            .queues
            .iter_mut()
            .map(|q| q.pop_front().unwrap_or_default())
            .collect())
    }
}

/// A policy that turns frames into actions.
#[derive(Debug)]
pub struct Policy {
    net: PolicyNet,
    config: PolicyNetConfig,
    tokenizer: Tokenizer,
    norm: NormStats,
    device: Device,
    rng: ChaCha8Rng,
    queue: ActionQueue,
    last_alpha: Vec<Option<Vec<f32>>>,
    chunks_planned: usize,
}

impl Policy {
    /// Wraps a network (its inference copy is used) with its tokenizer and statistics. `seed`
    /// seeds the sampler's noise.
    ///
    /// # Errors
    /// [`PolicyError::Config`] when the tokenizer or statistics do not fit `config`.
    pub fn new(
        net: &PolicyNet,
        config: PolicyNetConfig,
        tokenizer: Tokenizer,
        norm: NormStats,
        seed: u64,
    ) -> Result<Self> {
        check_contents(&config, &tokenizer, &norm)?;
        let queue = ActionQueue::new(config.policy.execute_steps);
        let net = net.valid();
        let device = net
            .devices()
            .first()
            .cloned()
            .unwrap_or_default()
            .without_autodiff();
        Ok(Policy {
            net,
            config,
            tokenizer,
            norm,
            device,
            rng: ChaCha8Rng::seed_from_u64(seed),
            queue,
            last_alpha: Vec::new(),
            chunks_planned: 0,
        })
    }

    /// Loads a checkpoint written by [`Policy::save`] or [`save_checkpoint`].
    ///
    /// # Errors
    /// See [`load_checkpoint`].
    pub fn load(weights: &Path, meta: &Path, device: &Device, seed: u64) -> Result<Self> {
        let (net, meta) = load_checkpoint(weights, meta, &device.clone().without_autodiff())?;
        Policy::new(&net, meta.config, meta.tokenizer, meta.norm, seed)
    }

    /// The policy with its network's ops on `kernels` (a loaded policy runs on
    /// [`actgaze_vision::Kernels::Fused`]).
    #[must_use]
    pub fn with_kernels(mut self, kernels: actgaze_vision::Kernels) -> Self {
        self.net = self.net.with_kernels(kernels);
        self
    }

    /// Saves the network, config, tokenizer and statistics (both files atomically).
    ///
    /// # Errors
    /// See [`save_checkpoint`].
    pub fn save(&self, weights: &Path, meta: &Path) -> Result<()> {
        let contents = CheckpointContents {
            config: self.config.clone(),
            tokenizer: self.tokenizer.clone(),
            norm: self.norm.clone(),
            extra: Default::default(),
        };
        save_checkpoint(&self.net, &contents, weights, meta)
    }

    /// Executes `execute_steps` actions of every chunk before replanning, instead of the
    /// checkpoint's `policy.execute_steps` (clears the queues).
    ///
    /// # Errors
    /// [`PolicyError::Config`] unless `1 <= execute_steps <= policy.chunk`.
    pub fn set_execute_steps(&mut self, execute_steps: usize) -> Result<()> {
        let chunk = self.config.policy.chunk;
        if !(1..=chunk).contains(&execute_steps) {
            return Err(PolicyError::config(
                "policy.execute_steps",
                format!("{execute_steps} is not in 1..={chunk} (policy.chunk)"),
            ));
        }
        self.config.policy.execute_steps = execute_steps;
        self.queue = ActionQueue::new(execute_steps);
        Ok(())
    }

    /// The network (inference copy).
    pub fn net(&self) -> &PolicyNet {
        &self.net
    }

    /// The network's configuration.
    pub fn config(&self) -> &PolicyNetConfig {
        &self.config
    }

    /// The tokenizer.
    pub fn tokenizer(&self) -> &Tokenizer {
        &self.tokenizer
    }

    /// The normalization statistics.
    pub fn norm(&self) -> &NormStats {
        &self.norm
    }

    /// Chunks planned since construction (one per environment per replanning).
    pub fn chunks_planned(&self) -> usize {
        self.chunks_planned
    }

    /// The attention map of the last chunk planned for environment `env`, `[views * 256]`.
    pub fn last_alpha(&self, env: usize) -> Option<&[f32]> {
        self.last_alpha.get(env).and_then(|a| a.as_deref())
    }

    /// Clears every environment's action queue (call at the start of each episode batch).
    pub fn reset(&mut self) {
        self.queue.clear();
        self.last_alpha.clear();
    }

    /// Clears one environment's queue (its episode restarted).
    pub fn reset_env(&mut self, env: usize) {
        self.queue.clear_env(env);
    }

    /// Plans one chunk per frame: normalize state, sample, denormalize actions.
    ///
    /// # Errors
    /// [`PolicyError::Shape`] for frames that do not fit the network.
    pub fn predict_chunk(&mut self, frames: &[Frame<'_>]) -> Result<ChunkPrediction> {
        let obs = build_observation(frames, &self.tokenizer, &self.norm.state, &self.device)?;
        let (b, h, a) = (
            frames.len(),
            self.config.policy.chunk,
            self.config.action_dim,
        );
        let noise = sample_noise(b * h * a, &mut self.rng);
        let noise = Tensor::<3>::from_data(TensorData::new(noise, [b, h, a]), &self.device);
        let out = self.net.sample(&obs, noise)?;
        let mut actions: Vec<f32> = out
            .actions
            .try_into_vec_as::<f32>()
            .expect("actions are f32");
        self.norm.action.denormalize(&mut actions);
        let alpha: Vec<f32> = out.alpha.try_into_vec_as::<f32>().expect("alpha is f32");
        let n = alpha.len() / b;
        self.chunks_planned += b;
        Ok(ChunkPrediction {
            actions: actions
                .chunks(h * a)
                .map(|c| c.chunks(a).map(<[f32]>::to_vec).collect())
                .collect(),
            alpha: alpha.chunks(n).map(<[f32]>::to_vec).collect(),
        })
    }

    /// The next action of every environment (a delta, whatever `policy.action_space` the
    /// network was trained in), replanning (a new chunk, of which the first
    /// `execute_steps` actions are queued) for each environment whose queue is empty.
    ///
    /// # Errors
    /// [`PolicyError::Shape`] for frames that do not fit the network, or when the number of
    /// frames changes without a [`Policy::reset`].
    pub fn select_action(&mut self, frames: &[Frame<'_>]) -> Result<Vec<Vec<f32>>> {
        if self.last_alpha.len() != frames.len() {
            self.last_alpha = vec![None; frames.len()];
        }
        let mut queue = std::mem::replace(&mut self.queue, ActionQueue::new(1));
        let actions = queue.next(frames.len(), |empty| {
            let subset: Vec<Frame<'_>> = empty.iter().map(|&i| frames[i]).collect();
            let mut plan = self.predict_chunk(&subset)?;
            for (&env, alpha) in empty.iter().zip(plan.alpha) {
                self.last_alpha[env] = Some(alpha);
            }
            if self.config.policy.action_space == ActionSpace::Relative {
                // Targets relative to the state the chunk was planned from become world targets.
                for (chunk, f) in plan.actions.iter_mut().zip(&subset) {
                    for a in chunk.iter_mut() {
                        for (v, s) in a.iter_mut().zip(f.state.iter()).take(ABSOLUTE_DIMS) {
                            *v += s;
                        }
                    }
                }
            }
            Ok(plan.actions)
        });
        self.queue = queue;
        let mut actions = actions?;
        if self.config.policy.action_space.is_target() {
            // Targets in the world become deltas against the state at the step they execute.
            for (a, f) in actions.iter_mut().zip(frames) {
                for (v, s) in a.iter_mut().zip(f.state.iter()).take(ABSOLUTE_DIMS) {
                    *v -= s;
                }
            }
        }
        Ok(actions)
    }
}
