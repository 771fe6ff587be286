//! Resumable training state: the network, the optimizer, the data/flow RNG and the step, saved
//! together so that `--resume` reaches the same weights as an uninterrupted run.
//!
//! Each stage keeps two alternating resume slots (`<stage>.resume-a.*`, `<stage>.resume-b.*`),
//! so an interruption while one is being written always leaves the other intact. A slot is its
//! policy checkpoint (safetensors + JSON, from `actgaze-policy`) and the optimizer's state
//! (`.optim`, burn's burnpack bytes), whose SHA-256 the JSON records.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use actgaze_core::config::Kernels;
use actgaze_core::run::{RunLayout, atomic_write, sha256_hex};
use actgaze_gaze::{GazeHead, load_gaze_head, save_gaze_head};
use actgaze_policy::{
    CheckpointContents, PolicyNet, PolicyNetConfig, load_checkpoint, save_checkpoint,
};
use burn::optim::ModuleOptimizer;
use burn::tensor::{Bytes, Device};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::context::TrainContext;
use crate::error::{Result, TrainError};

/// The exact position of a ChaCha8 generator.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    /// Seed, hex.
    pub seed: String,
    /// Stream.
    pub stream: u64,
    /// Word position, decimal (a u128).
    pub word_pos: String,
}

impl RngState {
    /// Captures `rng`.
    pub fn capture(rng: &ChaCha8Rng) -> Self {
        RngState {
            seed: rng.get_seed().iter().map(|b| format!("{b:02x}")).collect(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    /// Rebuilds the generator at the captured position.
    pub fn restore(&self) -> Option<ChaCha8Rng> {
        use rand::SeedableRng;
        if self.seed.len() != 64 {
            return None;
        }
        let mut seed = [0u8; 32];
        for (i, b) in seed.iter_mut().enumerate() {
            *b = u8::from_str_radix(&self.seed[2 * i..2 * i + 2], 16).ok()?;
        }
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(self.word_pos.parse().ok()?);
        Some(rng)
    }
}

/// Trainer fields stored in a checkpoint's JSON `extra`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainerState {
    /// The stage (`stage1`, `base`, `stage3`).
    pub stage: String,
    /// Optimization steps completed.
    pub step: usize,
    /// Whether the stage finished (step cap reached or stopping rule met).
    pub done: bool,
    /// Data and flow RNG after `step` steps.
    pub rng: RngState,
    /// Last validation action loss, if any.
    pub val_loss: Option<f32>,
    /// SHA-256 of the optimizer file of this slot (resume slots only).
    pub optim_sha256: Option<String>,
}

impl TrainerState {
    /// The state as a checkpoint `extra` map.
    pub fn to_extra(&self) -> BTreeMap<String, Value> {
        let mut m = BTreeMap::new();
        m.insert(
            "trainer".into(),
            serde_json::to_value(self).expect("trainer state serializes"),
        );
        m
    }

    /// Reads the trainer state from a checkpoint's `extra`.
    pub fn from_extra(extra: &BTreeMap<String, Value>) -> Option<Self> {
        serde_json::from_value(extra.get("trainer")?.clone()).ok()
    }
}

/// How a model of one kind is written to and read from a checkpoint pair (weights + JSON), with
/// trainer fields in the JSON's `extra`.
pub trait Saver<M> {
    /// Writes `model` with `extra`.
    ///
    /// # Errors
    /// Write errors naming the file.
    fn save(&self, model: &M, weights: &Path, meta: &Path, extra: Extra) -> Result<()>;
    /// Reads a model and its `extra` onto `device`.
    ///
    /// # Errors
    /// Read and validation errors naming the file.
    fn load(&self, weights: &Path, meta: &Path, device: &Device) -> Result<(M, Extra)>;
}

/// The JSON `extra` map of a checkpoint.
pub type Extra = BTreeMap<String, Value>;

/// Saves policy networks with their config, tokenizer and statistics; loads them with the
/// run's kernels.
pub struct PolicySaver {
    /// What is saved beside the weights.
    pub contents: CheckpointContents,
    /// The kernels a loaded network runs on (the config's `kernels`).
    pub kernels: Kernels,
}

impl PolicySaver {
    /// The saver of a run's networks of `config`.
    pub fn new(ctx: &TrainContext, config: &PolicyNetConfig) -> Self {
        PolicySaver {
            contents: crate::policy_stage::policy_contents(ctx, config),
            kernels: ctx.cfg.kernels,
        }
    }
}

impl Saver<PolicyNet> for PolicySaver {
    fn save(&self, model: &PolicyNet, weights: &Path, meta: &Path, extra: Extra) -> Result<()> {
        let mut contents = self.contents.clone();
        contents.extra.extend(extra);
        save_checkpoint(model, &contents, weights, meta)?;
        Ok(())
    }

    fn load(&self, weights: &Path, meta: &Path, device: &Device) -> Result<(PolicyNet, Extra)> {
        let (net, record) = load_checkpoint(weights, meta, device)?;
        Ok((net.with_kernels(self.kernels), record.extra))
    }
}

/// Saves gaze heads.
pub struct GazeSaver;

impl Saver<GazeHead> for GazeSaver {
    fn save(&self, model: &GazeHead, weights: &Path, meta: &Path, extra: Extra) -> Result<()> {
        save_gaze_head(model, weights, meta, extra)?;
        Ok(())
    }

    fn load(&self, weights: &Path, meta: &Path, device: &Device) -> Result<(GazeHead, Extra)> {
        let (head, record) = load_gaze_head(weights, meta, device)?;
        Ok((head, record.extra))
    }
}

/// Paths of one resume slot.
fn slot_paths(run: &RunLayout, stage: &str, slot: char) -> (PathBuf, PathBuf, PathBuf) {
    let name = format!("{stage}.resume-{slot}");
    (
        run.checkpoint(&name),
        run.checkpoint_meta(&name),
        run.root().join(format!("{name}.optim")),
    )
}

/// Saves the final output of a stage (`<name>.safetensors` + `<name>.json`).
///
/// # Errors
/// Checkpoint write errors.
pub fn save_output<M>(
    run: &RunLayout,
    name: &str,
    saver: &impl Saver<M>,
    model: &M,
    state: &TrainerState,
) -> Result<()> {
    saver.save(
        model,
        &run.checkpoint(name),
        &run.checkpoint_meta(name),
        state.to_extra(),
    )
}

/// Writes a resume slot: optimizer first, then the checkpoint whose JSON (written last) names
/// the optimizer's checksum.
///
/// # Errors
/// Write errors naming the file.
pub fn save_resume<M>(
    run: &RunLayout,
    saver: &impl Saver<M>,
    model: &M,
    optim: &ModuleOptimizer,
    state: &TrainerState,
    slot: char,
) -> Result<()> {
    let (weights, meta, optim_path) = slot_paths(run, &state.stage, slot);
    let bytes = optim.into_bytes().map_err(|e| TrainError::Resume {
        path: optim_path.clone(),
        reason: format!("cannot serialize the optimizer state: {e}"),
    })?;
    atomic_write(&optim_path, &bytes)?;
    let mut state = state.clone();
    state.optim_sha256 = Some(sha256_hex(&bytes));
    saver.save(model, &weights, &meta, state.to_extra())
}

/// A resume slot loaded back.
pub struct Resumed<M> {
    /// The model (on the training device).
    pub model: M,
    /// The optimizer with its state.
    pub optim: ModuleOptimizer,
    /// Trainer fields.
    pub state: TrainerState,
    /// The slot it came from, so the next save goes to the other one.
    pub slot: char,
}

fn load_slot<M>(
    run: &RunLayout,
    saver: &impl Saver<M>,
    stage: &str,
    slot: char,
    optim: ModuleOptimizer,
    device: &Device,
) -> Result<Resumed<M>> {
    let (weights, meta, optim_path) = slot_paths(run, stage, slot);
    let (model, extra) = saver.load(&weights, &meta, device)?;
    let state = TrainerState::from_extra(&extra).ok_or_else(|| TrainError::Resume {
        path: meta.clone(),
        reason: "no trainer state in `extra`".into(),
    })?;
    let bytes = actgaze_core::io::read(&optim_path)?;
    if state.optim_sha256.as_deref() != Some(sha256_hex(&bytes).as_str()) {
        return Err(TrainError::Resume {
            path: optim_path,
            reason: format!("checksum differs from the one {} records", meta.display()),
        });
    }
    let optim = optim
        .from_bytes(Bytes::from_bytes_vec(bytes))
        .map_err(|e| TrainError::Resume {
            path: optim_path.clone(),
            reason: format!("cannot decode the optimizer state: {e}"),
        })?;
    Ok(Resumed {
        model,
        optim,
        state,
        slot,
    })
}

/// Loads the newest valid resume slot of `stage`, or `None` when neither slot exists. A slot
/// that exists but fails validation is skipped when the other is valid; when no slot is valid,
/// the first error is returned.
///
/// # Errors
/// [`TrainError::Resume`] (or a checkpoint error) when slots exist but none is valid.
pub fn load_resume<M>(
    run: &RunLayout,
    saver: &impl Saver<M>,
    stage: &str,
    make_optim: impl Fn() -> ModuleOptimizer,
    device: &Device,
) -> Result<Option<Resumed<M>>> {
    let mut best: Option<Resumed<M>> = None;
    let mut first_err = None;
    for slot in ['a', 'b'] {
        if !slot_paths(run, stage, slot).1.is_file() {
            continue;
        }
        match load_slot(run, saver, stage, slot, make_optim(), device) {
            Ok(r) if best.as_ref().is_none_or(|b| r.state.step > b.state.step) => best = Some(r),
            Ok(_) => {}
            Err(e) => first_err = first_err.or(Some(e)),
        }
    }
    match (best, first_err) {
        (Some(b), _) => Ok(Some(b)),
        (None, Some(e)) => Err(e),
        (None, None) => Ok(None),
    }
}

/// Removes both resume slots of a finished stage.
pub fn clear_resume(run: &RunLayout, stage: &str) {
    for slot in ['a', 'b'] {
        let (w, m, o) = slot_paths(run, stage, slot);
        for p in [w, m, o] {
            let _ = std::fs::remove_file(p);
        }
    }
}

/// Where a stage's loop starts: fresh, or from its newest resume slot.
pub struct Start<M> {
    /// The model, with canonical parameter ids.
    pub model: M,
    /// The optimizer (with its state when resumed).
    pub optim: ModuleOptimizer,
    /// The data/flow generator at the start step.
    pub rng: ChaCha8Rng,
    /// Steps already taken.
    pub step: usize,
    /// The slot the next resume checkpoint goes to.
    pub slot: char,
    /// The last validation loss, when resumed.
    pub val_loss: Option<f32>,
}

/// The other resume slot.
pub fn other_slot(slot: char) -> char {
    if slot == 'a' { 'b' } else { 'a' }
}

/// Starts `stage`: from its newest resume slot when the context resumes and one exists
/// (truncating the metric lines written after it), else from `fresh()` (the model and the
/// stage's seeded generator). Either way the model gets canonical parameter ids, so the saved
/// optimizer state matches it.
///
/// # Errors
/// Resume-slot errors, and whatever `fresh` returns.
pub fn start_or_resume<M: burn::module::Module>(
    ctx: &mut crate::TrainContext,
    saver: &impl Saver<M>,
    stage: &str,
    make_optim: impl Fn() -> ModuleOptimizer,
    device: &Device,
    fresh: impl FnOnce(&crate::TrainContext) -> Result<(M, ChaCha8Rng)>,
) -> Result<Start<M>> {
    use crate::ids::canonical_param_ids;
    let resumed = if ctx.resume {
        load_resume(&ctx.run, saver, stage, &make_optim, device)?
    } else {
        None
    };
    match resumed {
        Some(Resumed {
            model,
            optim,
            state,
            slot,
        }) => {
            let rng = state.rng.restore().ok_or_else(|| TrainError::Resume {
                path: ctx.run.root().to_path_buf(),
                reason: format!("bad RNG state in the {stage} resume slot {slot}"),
            })?;
            ctx.truncate_metrics(stage, state.step)?;
            ctx.say(format!(
                "{stage}: resuming at step {} (slot {slot})",
                state.step
            ));
            Ok(Start {
                model: canonical_param_ids(model),
                optim,
                rng,
                step: state.step,
                slot: other_slot(slot),
                val_loss: state.val_loss,
            })
        }
        None => {
            let (model, rng) = fresh(ctx)?;
            Ok(Start {
                model: canonical_param_ids(model),
                optim: make_optim(),
                rng,
                step: 0,
                slot: 'a',
                val_loss: None,
            })
        }
    }
}
