//! `ActPolicy`: the configuration, the network and the normalizers of a LeRobot ACT checkpoint
//! directory, loaded, used and written back in the same layout.

use std::path::{Path, PathBuf};

use burn::tensor::{Bool, Device, Tensor};

use crate::config::ActConfig;
use crate::error::{ActError, Result};
use crate::model::{Act, ActTrace};
use crate::nn::Loader;
use crate::normalize::{Normalizer, Processor};
use crate::transformer::sinusoidal_1d;
use crate::weights::{
    RawTensor, StateDict, check_keys, expected_keys, read_safetensors, write_safetensors,
};

/// The preprocessor's file name.
pub const PREPROCESSOR: &str = "policy_preprocessor.json";
/// The postprocessor's file name.
pub const POSTPROCESSOR: &str = "policy_postprocessor.json";

/// A LeRobot ACT policy.
#[derive(Debug, Clone)]
pub struct ActPolicy {
    /// `config.json`.
    pub config: ActConfig,
    /// The network.
    pub model: Act,
    /// The preprocessor's `normalizer_processor` step, when the directory has one.
    pub normalizer: Option<Normalizer>,
    /// The postprocessor's `unnormalizer_processor` step, when the directory has one.
    pub unnormalizer: Option<Normalizer>,
}

/// `dir` itself when it holds `config.json`, else `dir/pretrained_model`.
fn model_dir(dir: &Path) -> PathBuf {
    if dir.join("config.json").exists() {
        dir.to_path_buf()
    } else {
        dir.join("pretrained_model")
    }
}

impl ActPolicy {
    /// Loads `dir` (a `pretrained_model/` directory, or one holding it): `config.json`,
    /// `model.safetensors` and, when present, the processors' normalizer steps.
    ///
    /// # Errors
    /// [`ActError`] naming the file that cannot be read, is refused, or does not fit.
    pub fn load(dir: &Path, device: &Device) -> Result<Self> {
        let dir = model_dir(dir);
        let config = ActConfig::from_file(&dir.join("config.json"))?;
        let weights = dir.join("model.safetensors");
        let dict = read_safetensors(&weights)?;
        let pre = dir.join(PREPROCESSOR);
        let post = dir.join(POSTPROCESSOR);
        let normalizer = if pre.exists() {
            Some(Normalizer::from_processor(&pre, "normalizer_processor")?)
        } else {
            None
        };
        let unnormalizer = if post.exists() {
            Some(Normalizer::from_processor(&post, "unnormalizer_processor")?)
        } else {
            None
        };
        let mut policy = Self::from_state_dict(config, &dict, &weights, device)?;
        policy.normalizer = normalizer;
        policy.unnormalizer = unnormalizer;
        Ok(policy)
    }

    /// Builds a policy without normalizers from a state dict (`path` names it in errors).
    ///
    /// # Errors
    /// [`ActError::Weights`] when the keys or shapes differ from what `config` implies.
    pub fn from_state_dict(
        config: ActConfig,
        dict: &StateDict,
        path: &Path,
        device: &Device,
    ) -> Result<Self> {
        check_keys(dict, &config, path)?;
        let loader = Loader::new(dict, device.clone(), path);
        let model = Act::load(&config, &loader)?;
        Ok(Self {
            config,
            model,
            normalizer: None,
            unnormalizer: None,
        })
    }

    /// A freshly initialized policy (no normalizers): every tensor of the state dict drawn from
    /// a seeded generator, weights uniform in `±1/sqrt(fan_in)`, norm scales and batch-norm
    /// variances around 1; the VAE's position encoding is LeRobot's fixed sinusoidal table.
    ///
    /// # Errors
    /// [`ActError::Config`] when `config` is refused.
    pub fn random(config: ActConfig, seed: u64, device: &Device) -> Result<Self> {
        config.validate(Path::new("(config)"))?;
        let mut state = seed ^ 0x9E37_79B9_7F4A_7C15;
        let mut uniform = move || {
            // splitmix64, to [-1, 1).
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            ((z >> 40) as f32 / (1u64 << 23) as f32) - 1.0
        };
        let mut dict = StateDict::new();
        for (key, shape) in expected_keys(&config) {
            let n: usize = shape.iter().product();
            let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
            let around_one = key.ends_with("running_var")
                || (key.ends_with(".weight") && (key.contains("norm") || key.contains(".bn")))
                || key.contains("downsample.1.weight");
            let scale = if shape.len() == 1 {
                0.1
            } else {
                1.0 / (fan_in as f32).sqrt()
            };
            let data = (0..n)
                .map(|_| {
                    let u = uniform();
                    if around_one {
                        1.0 + 0.25 * u
                    } else {
                        scale * u
                    }
                })
                .collect();
            dict.insert(key, RawTensor { shape, data });
        }
        if let Some(pe) = dict.get_mut("model.vae_encoder_pos_enc") {
            // A buffer, fixed in LeRobot: the sinusoidal table, not drawn.
            pe.data = sinusoidal_1d(pe.shape[1], pe.shape[2]);
        }
        Self::from_state_dict(config, &dict, Path::new("(random)"), device)
    }

    /// Writes `config.json` and `model.safetensors` (LeRobot's keys, shapes, F32) to `dir`,
    /// and the processor files with their statistics when the policy has normalizers.
    ///
    /// # Errors
    /// [`ActError::Io`] when a file cannot be written.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| ActError::io(dir, e))?;
        let config = dir.join("config.json");
        let text = serde_json::to_string_pretty(&self.config)
            .map_err(|e| ActError::config(&config, "(document)", e.to_string()))?;
        std::fs::write(&config, text).map_err(|e| ActError::io(&config, e))?;
        write_safetensors(&self.model.state_dict(), &dir.join("model.safetensors"))?;
        if let Some(n) = &self.normalizer {
            n.write_processor(dir, Processor::Pre)?;
        }
        if let Some(n) = &self.unnormalizer {
            n.write_processor(dir, Processor::Post)?;
        }
        Ok(())
    }

    /// The chunk from already-normalized inputs, normalized, with the intermediates.
    ///
    /// # Errors
    /// [`ActError::Input`] when the inputs do not fit the configuration.
    pub fn forward_normalized(
        &self,
        images: &[Tensor<4>],
        state: Option<Tensor<2>>,
        env_state: Option<Tensor<2>>,
    ) -> Result<ActTrace> {
        self.model.forward_traced(images, state, env_state)
    }

    /// LeRobot's `predict_action_chunk` between its pre- and postprocessor: raw images per
    /// camera (`[B, 3, H, W]`, float in [0, 1], in `input_features` order) and raw state
    /// (`[B, S]`) to the unnormalized chunk `[B, chunk_size, action_dim]`. Without processors
    /// the inputs and outputs pass unchanged.
    ///
    /// # Errors
    /// [`ActError::Input`] when the inputs do not fit the configuration or a statistic is
    /// missing.
    pub fn predict_action_chunk(
        &self,
        images: &[Tensor<4>],
        state: Option<Tensor<2>>,
        env_state: Option<Tensor<2>>,
    ) -> Result<Tensor<3>> {
        let (images, state, env_state) = self.normalize_inputs(images, state, env_state)?;
        let chunk = self
            .model
            .forward_traced(&images, state, env_state)?
            .actions;
        match &self.unnormalizer {
            Some(n) => n.apply(&self.config.action().0, chunk, true),
            None => Ok(chunk),
        }
    }

    /// The preprocessor's normalization of the inputs.
    ///
    /// # Errors
    /// [`ActError::Input`] when a statistic is missing.
    pub fn normalize_inputs(
        &self,
        images: &[Tensor<4>],
        state: Option<Tensor<2>>,
        env_state: Option<Tensor<2>>,
    ) -> Result<(Vec<Tensor<4>>, Option<Tensor<2>>, Option<Tensor<2>>)> {
        let Some(n) = &self.normalizer else {
            return Ok((images.to_vec(), state, env_state));
        };
        let cams = self.config.cameras_for(images.len())?;
        let images = images
            .iter()
            .zip(&cams)
            .map(|(img, (name, _))| n.apply(name, img.clone(), false))
            .collect::<Result<Vec<_>>>()?;
        let state = match (state, self.config.state()) {
            (Some(s), Some((name, _))) => Some(n.apply(&name, s, false)?),
            (s, _) => s,
        };
        let env_state = match (env_state, self.config.env_state()) {
            (Some(s), Some((name, _))) => Some(n.apply(&name, s, false)?),
            (s, _) => s,
        };
        Ok((images, state, env_state))
    }

    /// Normalizes an action chunk `[B, chunk, action_dim]` with the preprocessor's statistics
    /// (LeRobot normalizes the dataset's actions there before the loss); unchanged without a
    /// preprocessor.
    ///
    /// # Errors
    /// [`ActError::Input`] when a statistic is missing.
    pub fn normalize_actions(&self, actions: Tensor<3>) -> Result<Tensor<3>> {
        match &self.normalizer {
            Some(n) => n.apply(&self.config.action().0, actions, false),
            None => Ok(actions),
        }
    }
}

/// ACT's L1 chunk loss per sample, LeRobot's `(|a - a_hat| * ~is_pad).mean()` taken per sample:
/// the mean over the chunk steps and action dimensions of `|target - predicted|`, padded steps
/// (`is_pad: [B, chunk]`, `true` = padded) contributing zero but still counted. Both chunks
/// `[B, chunk, action_dim]`, normalized. Returns `[B]`.
///
/// # Errors
/// [`ActError::Input`] when the shapes differ.
pub fn l1_chunk_loss(
    predicted: Tensor<3>,
    target: Tensor<3>,
    is_pad: Option<Tensor<2, Bool>>,
) -> Result<Tensor<1>> {
    let [b, chunk, dim] = predicted.dims();
    if target.dims() != [b, chunk, dim] {
        return Err(ActError::Input(format!(
            "target chunk {:?} for a prediction of {:?}",
            target.dims(),
            [b, chunk, dim]
        )));
    }
    let mut err = (target - predicted).abs();
    if let Some(pad) = is_pad {
        if pad.dims() != [b, chunk] {
            return Err(ActError::Input(format!(
                "is_pad {:?} for a chunk of {:?}",
                pad.dims(),
                [b, chunk]
            )));
        }
        let keep = pad.bool_not().float().unsqueeze_dim::<3>(2);
        err = err * keep;
    }
    Ok(err.reshape([b, chunk * dim]).mean_dim(1).reshape([b]))
}
