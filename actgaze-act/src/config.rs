//! `pretrained_model/config.json` of a LeRobot 0.4.4 ACT policy: parsed with serde (unknown keys
//! ignored) and checked against what this crate builds; anything else is refused with an error
//! naming the file and the key.

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

use serde::de::{MapAccess, Visitor};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::error::{ActError, Result};

/// The kind of a feature, as LeRobot's `FeatureType` names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum FeatureType {
    /// A camera image `[3, H, W]`.
    #[serde(rename = "VISUAL")]
    Visual,
    /// The robot's proprioceptive state `[S]`.
    #[serde(rename = "STATE")]
    State,
    /// An environment state vector `[E]`.
    #[serde(rename = "ENV")]
    Env,
    /// The action `[A]`.
    #[serde(rename = "ACTION")]
    Action,
}

/// One input or output feature.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Feature {
    /// Its kind.
    #[serde(rename = "type")]
    pub kind: FeatureType,
    /// Its shape, without the batch dimension.
    pub shape: Vec<usize>,
}

/// Features in the order the file lists them (the order of LeRobot's cameras matters: it is the
/// order of the encoder's image tokens).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Features(pub Vec<(String, Feature)>);

impl Features {
    /// The features of one kind, in file order.
    pub fn of(&self, kind: FeatureType) -> impl Iterator<Item = (&str, &Feature)> {
        self.0
            .iter()
            .filter(move |(_, f)| f.kind == kind)
            .map(|(n, f)| (n.as_str(), f))
    }
}

impl<'de> Deserialize<'de> for Features {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> std::result::Result<Self, D::Error> {
        struct Ordered;
        impl<'de> Visitor<'de> for Ordered {
            type Value = Features;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a map of feature name to {type, shape}")
            }
            fn visit_map<A: MapAccess<'de>>(
                self,
                mut map: A,
            ) -> std::result::Result<Features, A::Error> {
                let mut out = Vec::new();
                while let Some((name, feature)) = map.next_entry::<String, Feature>()? {
                    out.push((name, feature));
                }
                Ok(Features(out))
            }
        }
        deserializer.deserialize_map(Ordered)
    }
}

impl Serialize for Features {
    fn serialize<S: Serializer>(&self, serializer: S) -> std::result::Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for (name, feature) in &self.0 {
            map.serialize_entry(name, feature)?;
        }
        map.end()
    }
}

/// The feed-forward activation of the transformer layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// `relu`.
    Relu,
    /// `gelu` (the exact, erf-based one, as torch's default).
    Gelu,
}

/// The fields of LeRobot's `ACTConfig` this crate reads (others in the file are ignored).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ActConfig {
    /// The policy type: must be `act`.
    #[serde(rename = "type")]
    pub policy_type: String,
    /// Observation steps: ACT uses 1.
    #[serde(default = "one")]
    pub n_obs_steps: usize,
    /// Inputs, in file order.
    pub input_features: Features,
    /// Outputs (one `ACTION`).
    pub output_features: Features,
    /// Actions predicted per forward pass.
    pub chunk_size: usize,
    /// Actions executed per chunk.
    pub n_action_steps: usize,
    /// Feature type (`VISUAL`, `STATE`, ...) to `MEAN_STD` / `MIN_MAX` / `IDENTITY`.
    #[serde(default)]
    pub normalization_mapping: BTreeMap<String, String>,
    /// Must be `resnet18`.
    pub vision_backbone: String,
    /// Torchvision weights the backbone started from (irrelevant once trained).
    #[serde(default)]
    pub pretrained_backbone_weights: Option<String>,
    /// Dilated layer4 (refused: torchvision's BasicBlock does not support it either).
    #[serde(default = "no")]
    pub replace_final_stride_with_dilation: serde_json::Value,
    /// Pre-norm transformer layers.
    pub pre_norm: bool,
    /// Transformer width.
    pub dim_model: usize,
    /// Attention heads.
    pub n_heads: usize,
    /// Feed-forward width.
    pub dim_feedforward: usize,
    /// `relu` or `gelu`.
    pub feedforward_activation: String,
    /// Encoder layers.
    pub n_encoder_layers: usize,
    /// Decoder layers.
    pub n_decoder_layers: usize,
    /// Whether a VAE encoder was trained (its weights are then in the checkpoint).
    pub use_vae: bool,
    /// Latent size of the VAE.
    pub latent_dim: usize,
    /// VAE encoder layers.
    pub n_vae_encoder_layers: usize,
    /// Temporal ensembling: must be null.
    #[serde(default)]
    pub temporal_ensemble_coeff: Option<f64>,
    /// Dropout (training only).
    #[serde(default)]
    pub dropout: f64,
    /// KL weight (training only).
    #[serde(default)]
    pub kl_weight: f64,
    /// AdamW's learning rate of every parameter outside the backbone (training only; LeRobot's
    /// default 1e-5).
    #[serde(default = "lr_default")]
    pub optimizer_lr: f64,
    /// AdamW's decoupled weight decay, all parameters (training only; LeRobot's default 1e-4).
    #[serde(default = "weight_decay_default")]
    pub optimizer_weight_decay: f64,
    /// AdamW's learning rate of the `model.backbone.*` parameters (training only; LeRobot's
    /// default 1e-5).
    #[serde(default = "lr_default")]
    pub optimizer_lr_backbone: f64,
}

fn lr_default() -> f64 {
    1e-5
}

fn weight_decay_default() -> f64 {
    1e-4
}

fn one() -> usize {
    1
}

fn no() -> serde_json::Value {
    serde_json::Value::Bool(false)
}

impl ActConfig {
    /// Reads and checks `path` (a `config.json`).
    ///
    /// # Errors
    /// [`ActError::Io`] when it cannot be read, [`ActError::Config`] naming the key when it does
    /// not parse or asks for something unsupported.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| ActError::io(path, e))?;
        Self::from_json(&text, path)
    }

    /// Parses and checks `text`; `path` names it in errors.
    ///
    /// # Errors
    /// [`ActError::Config`] naming the key.
    pub fn from_json(text: &str, path: &Path) -> Result<Self> {
        let config: Self = serde_json::from_str(text).map_err(|e| {
            // serde names a missing field or a bad value in its message; keep it whole.
            let msg = e.to_string();
            let key = msg
                .split('`')
                .nth(1)
                .map_or_else(|| "(document)".to_string(), str::to_string);
            ActError::config(path, key, msg)
        })?;
        config.validate(path)?;
        Ok(config)
    }

    /// The activation named by `feedforward_activation` (checked by [`Self::validate`]).
    pub fn activation(&self) -> Activation {
        if self.feedforward_activation == "gelu" {
            Activation::Gelu
        } else {
            Activation::Relu
        }
    }

    /// The image features (cameras) in file order, with `(H, W)`.
    pub fn cameras(&self) -> Vec<(String, [usize; 2])> {
        self.input_features
            .of(FeatureType::Visual)
            .map(|(n, f)| (n.to_string(), [f.shape[1], f.shape[2]]))
            .collect()
    }

    /// [`ActConfig::cameras`], checked against `images` given ones.
    ///
    /// # Errors
    /// [`ActError::Input`] when their counts differ.
    pub fn cameras_for(&self, images: usize) -> Result<Vec<(String, [usize; 2])>> {
        let cams = self.cameras();
        if images != cams.len() {
            return Err(ActError::Input(format!(
                "{images} images for {} cameras",
                cams.len()
            )));
        }
        Ok(cams)
    }

    /// The robot state's name and size, if any.
    pub fn state(&self) -> Option<(String, usize)> {
        self.input_features
            .of(FeatureType::State)
            .next()
            .map(|(n, f)| (n.to_string(), f.shape[0]))
    }

    /// The environment state's name and size, if any.
    pub fn env_state(&self) -> Option<(String, usize)> {
        self.input_features
            .of(FeatureType::Env)
            .next()
            .map(|(n, f)| (n.to_string(), f.shape[0]))
    }

    /// The action's name and size.
    pub fn action(&self) -> (String, usize) {
        self.output_features
            .of(FeatureType::Action)
            .next()
            .map_or_else(
                || ("action".to_string(), 0),
                |(n, f)| (n.to_string(), f.shape[0]),
            )
    }

    /// The number of 1-D tokens before the image tokens: the latent, the state, the env state.
    pub fn n_1d_tokens(&self) -> usize {
        1 + usize::from(self.state().is_some()) + usize::from(self.env_state().is_some())
    }

    /// Checks that this crate builds what the configuration asks for.
    ///
    /// # Errors
    /// [`ActError::Config`] naming `path` and the key.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let err = |key: &str, msg: String| Err(ActError::config(path, key, msg));
        if self.policy_type != "act" {
            return err(
                "type",
                format!("is {:?}; only \"act\" is read", self.policy_type),
            );
        }
        if self.vision_backbone != "resnet18" {
            return err(
                "vision_backbone",
                format!("is {:?}; only \"resnet18\" is built", self.vision_backbone),
            );
        }
        if let Some(c) = self.temporal_ensemble_coeff {
            return err(
                "temporal_ensemble_coeff",
                format!("is {c}; temporal ensembling is not implemented (must be null)"),
            );
        }
        if !matches!(self.feedforward_activation.as_str(), "relu" | "gelu") {
            return err(
                "feedforward_activation",
                format!(
                    "is {:?}; only \"relu\" and \"gelu\" are built",
                    self.feedforward_activation
                ),
            );
        }
        let dilated = match &self.replace_final_stride_with_dilation {
            serde_json::Value::Null => false,
            serde_json::Value::Bool(b) => *b,
            serde_json::Value::Number(n) => n.as_f64() != Some(0.0),
            other => {
                return err(
                    "replace_final_stride_with_dilation",
                    format!("is {other}; expected a boolean"),
                );
            }
        };
        if dilated {
            return err(
                "replace_final_stride_with_dilation",
                "is true; a dilated layer4 is not built (torchvision's ResNet-18 BasicBlock \
                 refuses dilation too)"
                    .to_string(),
            );
        }
        if self.n_obs_steps != 1 {
            return err(
                "n_obs_steps",
                format!("is {}; ACT uses 1", self.n_obs_steps),
            );
        }
        self.validate_sizes(path)?;
        self.validate_features(path)?;
        self.validate_normalization(path)
    }

    fn validate_sizes(&self, path: &Path) -> Result<()> {
        let err = |key: &str, msg: String| Err(ActError::config(path, key, msg));
        if self.dim_model == 0 || self.n_heads == 0 || !self.dim_model.is_multiple_of(self.n_heads)
        {
            return err(
                "n_heads",
                format!(
                    "{} heads do not divide dim_model {}",
                    self.n_heads, self.dim_model
                ),
            );
        }
        if !self.dim_model.is_multiple_of(4) {
            return err(
                "dim_model",
                format!(
                    "is {}; the 2-D position embedding needs a multiple of 4",
                    self.dim_model
                ),
            );
        }
        for (key, v) in [
            ("chunk_size", self.chunk_size),
            ("dim_feedforward", self.dim_feedforward),
            ("latent_dim", self.latent_dim),
        ] {
            if v == 0 {
                return err(key, "is 0".to_string());
            }
        }
        if self.n_action_steps > self.chunk_size {
            return err(
                "n_action_steps",
                format!(
                    "{} exceeds chunk_size {}",
                    self.n_action_steps, self.chunk_size
                ),
            );
        }
        Ok(())
    }

    fn validate_features(&self, path: &Path) -> Result<()> {
        let err = |key: String, msg: String| Err(ActError::config(path, key, msg));
        for (name, f) in &self.input_features.0 {
            let key = format!("input_features.{name}.shape");
            match f.kind {
                FeatureType::Visual => {
                    if f.shape.len() != 3 || f.shape[0] != 3 || f.shape[1] == 0 || f.shape[2] == 0 {
                        return err(key, format!("is {:?}; an image must be [3, H, W]", f.shape));
                    }
                }
                FeatureType::State | FeatureType::Env => {
                    if f.shape.len() != 1 || f.shape[0] == 0 {
                        return err(key, format!("is {:?}; expected [n]", f.shape));
                    }
                }
                FeatureType::Action => {
                    return err(
                        format!("input_features.{name}.type"),
                        "an ACTION is not an input".to_string(),
                    );
                }
            }
        }
        for kind in [FeatureType::State, FeatureType::Env] {
            if self.input_features.of(kind).count() > 1 {
                return err(
                    "input_features".to_string(),
                    format!("more than one {kind:?} feature"),
                );
            }
        }
        if self.input_features.of(FeatureType::Visual).next().is_none()
            && self.env_state().is_none()
        {
            return err(
                "input_features".to_string(),
                "ACT needs an image or an environment state".to_string(),
            );
        }
        let actions: Vec<_> = self.output_features.of(FeatureType::Action).collect();
        if actions.len() != 1 || self.output_features.0.len() != 1 {
            return err(
                "output_features".to_string(),
                "must hold exactly one ACTION".to_string(),
            );
        }
        if actions[0].1.shape.len() != 1 || actions[0].1.shape[0] == 0 {
            return err(
                format!("output_features.{}.shape", actions[0].0),
                format!("is {:?}; expected [n]", actions[0].1.shape),
            );
        }
        Ok(())
    }

    fn validate_normalization(&self, path: &Path) -> Result<()> {
        for (kind, mode) in &self.normalization_mapping {
            if !matches!(mode.as_str(), "MEAN_STD" | "MIN_MAX" | "IDENTITY") {
                return Err(ActError::config(
                    path,
                    format!("normalization_mapping.{kind}"),
                    format!("is {mode:?}; expected MEAN_STD, MIN_MAX or IDENTITY"),
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SAMPLE: &str = r#"{
        "type": "act",
        "n_obs_steps": 1,
        "input_features": {
            "observation.state": {"type": "STATE", "shape": [14]},
            "observation.images.top": {"type": "VISUAL", "shape": [3, 480, 640]},
            "observation.images.angle": {"type": "VISUAL", "shape": [3, 240, 320]}
        },
        "output_features": {"action": {"type": "ACTION", "shape": [14]}},
        "device": "cpu",
        "use_amp": false,
        "chunk_size": 100,
        "n_action_steps": 100,
        "normalization_mapping": {"VISUAL": "MEAN_STD", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"},
        "vision_backbone": "resnet18",
        "pretrained_backbone_weights": "ResNet18_Weights.IMAGENET1K_V1",
        "replace_final_stride_with_dilation": false,
        "pre_norm": false,
        "dim_model": 512,
        "n_heads": 8,
        "dim_feedforward": 3200,
        "feedforward_activation": "relu",
        "n_encoder_layers": 4,
        "n_decoder_layers": 1,
        "use_vae": true,
        "latent_dim": 32,
        "n_vae_encoder_layers": 4,
        "temporal_ensemble_coeff": null,
        "dropout": 0.1,
        "kl_weight": 10.0,
        "optimizer_lr": 1e-05
    }"#;

    fn with(key: &str, value: serde_json::Value) -> String {
        let mut v: serde_json::Value = serde_json::from_str(SAMPLE).expect("sample parses");
        v[key] = value;
        v.to_string()
    }

    fn refused_key(text: &str) -> String {
        match ActConfig::from_json(text, Path::new("dir/config.json")) {
            Err(e @ ActError::Config { .. }) => {
                assert!(e.to_string().starts_with("dir/config.json: "), "{e}");
                let ActError::Config { key, .. } = e else {
                    unreachable!()
                };
                key
            }
            other => panic!("expected a config error, got {other:?}"),
        }
    }

    #[test]
    fn sample_parses_in_file_order() {
        let c = ActConfig::from_json(SAMPLE, Path::new("config.json")).expect("valid");
        assert_eq!(c.dim_model, 512);
        assert_eq!(c.activation(), Activation::Relu);
        // File order, not sorted order: "top" comes before "angle".
        let cams = c.cameras();
        assert_eq!(
            cams,
            vec![
                ("observation.images.top".to_string(), [480, 640]),
                ("observation.images.angle".to_string(), [240, 320]),
            ]
        );
        assert_eq!(c.state(), Some(("observation.state".to_string(), 14)));
        assert_eq!(c.env_state(), None);
        assert_eq!(c.action(), ("action".to_string(), 14));
        assert_eq!(c.n_1d_tokens(), 2);
    }

    #[test]
    fn refusals_name_the_key() {
        use serde_json::json;
        assert_eq!(refused_key(&with("type", json!("diffusion"))), "type");
        assert_eq!(
            refused_key(&with("vision_backbone", json!("resnet34"))),
            "vision_backbone"
        );
        assert_eq!(
            refused_key(&with("temporal_ensemble_coeff", json!(0.01))),
            "temporal_ensemble_coeff"
        );
        assert_eq!(
            refused_key(&with("feedforward_activation", json!("glu"))),
            "feedforward_activation"
        );
        assert_eq!(
            refused_key(&with("replace_final_stride_with_dilation", json!(true))),
            "replace_final_stride_with_dilation"
        );
        let mut v: serde_json::Value = serde_json::from_str(SAMPLE).expect("sample parses");
        v["input_features"]["observation.images.top"]["shape"] = json!([1, 480, 640]);
        assert_eq!(
            refused_key(&v.to_string()),
            "input_features.observation.images.top.shape"
        );
        v["input_features"]["observation.images.top"]["shape"] = json!([480, 640]);
        assert_eq!(
            refused_key(&v.to_string()),
            "input_features.observation.images.top.shape"
        );
        assert_eq!(refused_key(&with("n_heads", json!(7))), "n_heads");
        let mut v: serde_json::Value = serde_json::from_str(SAMPLE).expect("sample parses");
        v.as_object_mut().expect("object").remove("dim_model");
        assert_eq!(refused_key(&v.to_string()), "dim_model");
    }

    #[test]
    fn gelu_and_a_null_dilation_are_accepted() {
        let mut v: serde_json::Value = serde_json::from_str(SAMPLE).expect("sample parses");
        v["feedforward_activation"] = serde_json::json!("gelu");
        v["replace_final_stride_with_dilation"] = serde_json::json!(0);
        let c = ActConfig::from_json(&v.to_string(), Path::new("c.json")).expect("valid");
        assert_eq!(c.activation(), Activation::Gelu);
    }
}
