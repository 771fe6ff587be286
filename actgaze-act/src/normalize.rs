//! LeRobot 0.4.4's normalizer and unnormalizer processor steps: `policy_preprocessor.json`'s
//! `normalizer_processor` and `policy_postprocessor.json`'s `unnormalizer_processor`, each with
//! its statistics in the `state_file` beside it (`<feature>.mean`, `.std`, `.min`, `.max`).
//!
//! `MEAN_STD`: `(x - mean) / (std + eps)`, inverse `x * std + mean`. `MIN_MAX`:
//! `2 (x - min) / (max - min) - 1` (a zero range replaced by `eps`), inverse
//! `(x + 1) / 2 * (max - min) + min`. `IDENTITY`: unchanged. The mode of a feature is the
//! step's `norm_map` entry for its type.

use std::collections::BTreeMap;
use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};
use serde::Deserialize;

use crate::config::{FeatureType, Features};
use crate::error::{ActError, Result};
use crate::weights::{StateDict, f32_tensor};

/// How one feature is normalized.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NormMode {
    /// `(x - mean) / (std + eps)`.
    MeanStd,
    /// To `[-1, 1]` from `[min, max]`.
    MinMax,
    /// Unchanged.
    Identity,
}

impl NormMode {
    fn parse(s: &str) -> Option<Self> {
        match s {
            "MEAN_STD" => Some(Self::MeanStd),
            "MIN_MAX" => Some(Self::MinMax),
            "IDENTITY" => Some(Self::Identity),
            _ => None,
        }
    }

    /// LeRobot's name.
    pub fn name(self) -> &'static str {
        match self {
            Self::MeanStd => "MEAN_STD",
            Self::MinMax => "MIN_MAX",
            Self::Identity => "IDENTITY",
        }
    }
}

/// One (un)normalizer step: its features, modes and statistics.
#[derive(Debug, Clone, PartialEq)]
pub struct Normalizer {
    /// Added to `std` (LeRobot's default 1e-8).
    pub eps: f32,
    /// The features it handles.
    pub features: Features,
    /// Feature type name (`VISUAL`, ...) to mode name.
    pub norm_map: BTreeMap<String, String>,
    /// `<feature>.<stat>` for the statistics the modes use.
    pub stats: StateDict,
}

#[derive(Deserialize)]
struct Pipeline {
    steps: Vec<Step>,
}

#[derive(Deserialize)]
struct Step {
    registry_name: String,
    config: StepConfigIn,
    #[serde(default)]
    state_file: Option<String>,
}

/// A step's config: a normalizer's, or another step's (ignored). Untagged (buffered by serde
/// in document order), not a `serde_json::Value`, whose maps would sort the features.
#[derive(Deserialize)]
#[serde(untagged)]
enum StepConfigIn {
    Norm(StepConfig),
    Other(serde::de::IgnoredAny),
}

#[derive(Deserialize)]
struct StepConfig {
    #[serde(default = "default_eps")]
    eps: f32,
    features: Features,
    norm_map: BTreeMap<String, String>,
}

fn default_eps() -> f32 {
    1e-8
}

fn type_name(kind: FeatureType) -> &'static str {
    match kind {
        FeatureType::Visual => "VISUAL",
        FeatureType::State => "STATE",
        FeatureType::Env => "ENV",
        FeatureType::Action => "ACTION",
    }
}

fn stat_names(mode: NormMode) -> &'static [&'static str] {
    match mode {
        NormMode::MeanStd => &["mean", "std"],
        NormMode::MinMax => &["min", "max"],
        NormMode::Identity => &[],
    }
}

/// Reads the F32 tensors of `path` whose keys are in `keys` (others, of any dtype, are skipped).
fn read_stats(path: &Path, keys: &[String]) -> Result<StateDict> {
    let bytes = std::fs::read(path).map_err(|e| ActError::io(path, e))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| ActError::weights(path, format!("not a safetensors file: {e}")))?;
    let mut out = StateDict::new();
    for key in keys {
        let view = st
            .tensor(key)
            .map_err(|_| ActError::weights(path, format!("missing statistic `{key}`")))?;
        out.insert(key.clone(), f32_tensor(&view, path, key)?);
    }
    Ok(out)
}

impl Normalizer {
    /// Reads the step named `registry_name` of the processor file `path` and its statistics.
    ///
    /// # Errors
    /// [`ActError::Config`] naming the key when the step is absent or malformed, or a mode
    /// unknown; [`ActError::Weights`] when a statistic a mode needs is missing.
    pub fn from_processor(path: &Path, registry_name: &str) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| ActError::io(path, e))?;
        let pipeline: Pipeline = serde_json::from_str(&text)
            .map_err(|e| ActError::config(path, "steps", e.to_string()))?;
        let (i, step) = pipeline
            .steps
            .iter()
            .enumerate()
            .find(|(_, s)| s.registry_name == registry_name)
            .ok_or_else(|| ActError::config(path, "steps", format!("no `{registry_name}` step")))?;
        let key = |k: &str| format!("steps.{i}.{k}");
        let StepConfigIn::Norm(config) = &step.config else {
            return Err(ActError::config(
                path,
                key("config"),
                "is not a normalizer's config (eps, features, norm_map)",
            ));
        };
        let state_file = step
            .state_file
            .as_ref()
            .ok_or_else(|| ActError::config(path, key("state_file"), "missing"))?;
        let mut keys = Vec::new();
        for (name, f) in &config.features.0 {
            let t = type_name(f.kind);
            let mode = match config.norm_map.get(t) {
                None => NormMode::Identity,
                Some(m) => NormMode::parse(m).ok_or_else(|| {
                    ActError::config(path, key(&format!("config.norm_map.{t}")), format!("{m:?}"))
                })?,
            };
            keys.extend(stat_names(mode).iter().map(|s| format!("{name}.{s}")));
        }
        let dir = path.parent().unwrap_or(Path::new("."));
        let stats = read_stats(&dir.join(state_file), &keys)?;
        Ok(Self {
            eps: config.eps,
            features: config.features.clone(),
            norm_map: config.norm_map.clone(),
            stats,
        })
    }

    /// The mode of feature `name`; `None` when the step does not handle it.
    pub fn mode(&self, name: &str) -> Option<NormMode> {
        let (_, f) = self.features.0.iter().find(|(n, _)| n == name)?;
        Some(
            self.norm_map
                .get(type_name(f.kind))
                .and_then(|m| NormMode::parse(m))
                .unwrap_or(NormMode::Identity),
        )
    }

    fn stat<const D: usize>(&self, name: &str, stat: &str, device: &Device) -> Result<Tensor<D>> {
        let key = format!("{name}.{stat}");
        let t = self
            .stats
            .get(&key)
            .ok_or_else(|| ActError::Input(format!("no statistic `{key}`")))?;
        if t.shape.len() > D {
            return Err(ActError::Input(format!(
                "`{key}` has rank {}",
                t.shape.len()
            )));
        }
        let mut shape = [1usize; D];
        shape[D - t.shape.len()..].copy_from_slice(&t.shape);
        Ok(Tensor::from_data(
            TensorData::new(t.data.clone(), shape),
            device,
        ))
    }

    /// Normalizes (`inverse = false`) or unnormalizes feature `name`, its statistics broadcast
    /// over the leading (batch, time) dimensions; a feature the step does not handle passes.
    ///
    /// # Errors
    /// [`ActError::Input`] when a statistic is missing.
    pub fn apply<const D: usize>(
        &self,
        name: &str,
        x: Tensor<D>,
        inverse: bool,
    ) -> Result<Tensor<D>> {
        let device = x.device();
        match self.mode(name) {
            None | Some(NormMode::Identity) => Ok(x),
            Some(NormMode::MeanStd) => {
                let mean = self.stat::<D>(name, "mean", &device)?;
                let std = self.stat::<D>(name, "std", &device)?;
                Ok(if inverse {
                    x * std + mean
                } else {
                    (x - mean) / (std + self.eps)
                })
            }
            Some(NormMode::MinMax) => {
                let min = self.stat::<D>(name, "min", &device)?;
                let max = self.stat::<D>(name, "max", &device)?;
                let range = max - min.clone();
                let zero = range.clone().equal_elem(0.0);
                let range = range.mask_fill(zero, self.eps);
                Ok(if inverse {
                    (x + 1.0) / 2.0 * range + min
                } else {
                    (x - min) / range * 2.0 - 1.0
                })
            }
        }
    }
}

#[derive(serde::Serialize)]
struct PipelineOut<'a> {
    name: &'a str,
    steps: Vec<StepOut<'a>>,
}

#[derive(serde::Serialize)]
struct StepOut<'a> {
    registry_name: &'a str,
    config: StepConfigOut<'a>,
    #[serde(skip_serializing_if = "Option::is_none")]
    state_file: Option<&'a str>,
}

#[derive(serde::Serialize)]
#[serde(untagged)]
enum StepConfigOut<'a> {
    Norm {
        eps: f32,
        features: &'a Features,
        norm_map: &'a BTreeMap<String, String>,
    },
    Other(serde_json::Value),
}

/// Which processor file a [`Normalizer`] is written as.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Processor {
    /// `policy_preprocessor.json`: rename, to-batch, device, then `normalizer_processor`.
    Pre,
    /// `policy_postprocessor.json`: `unnormalizer_processor`, then device.
    Post,
}

impl Normalizer {
    /// Writes the processor file LeRobot 0.4.4 reads (`policy_preprocessor.json` or
    /// `policy_postprocessor.json`) and its statistics file, in `dir`, with LeRobot's step list
    /// (the other steps carry no state: no renames, CPU, dtype kept).
    ///
    /// # Errors
    /// [`ActError::Io`] or [`ActError::Weights`] when a file cannot be written.
    pub fn write_processor(&self, dir: &Path, which: Processor) -> Result<()> {
        use serde_json::json;
        let norm = StepConfigOut::Norm {
            eps: self.eps,
            features: &self.features,
            norm_map: &self.norm_map,
        };
        let step = |registry_name, config, state_file| StepOut {
            registry_name,
            config,
            state_file,
        };
        let device = || {
            let config = json!({"device": "cpu", "float_dtype": null});
            step("device_processor", StepConfigOut::Other(config), None)
        };
        let (file, name, state_file, steps) = match which {
            Processor::Pre => {
                let state_file = "policy_preprocessor_step_3_normalizer_processor.safetensors";
                let steps = vec![
                    step(
                        "rename_observations_processor",
                        StepConfigOut::Other(json!({"rename_map": {}})),
                        None,
                    ),
                    step("to_batch_processor", StepConfigOut::Other(json!({})), None),
                    device(),
                    step("normalizer_processor", norm, Some(state_file)),
                ];
                (
                    crate::policy::PREPROCESSOR,
                    "policy_preprocessor",
                    state_file,
                    steps,
                )
            }
            Processor::Post => {
                let state_file = "policy_postprocessor_step_0_unnormalizer_processor.safetensors";
                let steps = vec![
                    step("unnormalizer_processor", norm, Some(state_file)),
                    device(),
                ];
                (
                    crate::policy::POSTPROCESSOR,
                    "policy_postprocessor",
                    state_file,
                    steps,
                )
            }
        };
        let path = dir.join(file);
        // Serialized from structs, not through `serde_json::Value` (whose maps sort their keys):
        // the features keep their order.
        let text = serde_json::to_string_pretty(&PipelineOut { name, steps })
            .map_err(|e| ActError::config(&path, "(document)", e.to_string()))?;
        std::fs::write(&path, text).map_err(|e| ActError::io(&path, e))?;
        crate::weights::write_safetensors(&self.stats, &dir.join(state_file))
    }
}
