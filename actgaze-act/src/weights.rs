//! The torch state dict as LeRobot saves it (`model.safetensors`, f32 tensors named like
//! `model.encoder.layers.0.linear1.weight`), read and written with the `safetensors` crate, and
//! the list of keys and shapes an [`ActConfig`] implies.

use std::collections::BTreeMap;
use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};
use safetensors::tensor::{Dtype, TensorView};

use crate::config::ActConfig;
use crate::error::{ActError, Result};

/// One tensor of a state dict: its shape and its f32 values, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct RawTensor {
    /// Shape, as torch has it.
    pub shape: Vec<usize>,
    /// Values, row-major.
    pub data: Vec<f32>,
}

impl RawTensor {
    /// A burn tensor of rank `D` on `device`; `None` when the rank differs.
    pub fn to_tensor<const D: usize>(&self, device: &Device) -> Option<Tensor<D>> {
        let shape: [usize; D] = self.shape.clone().try_into().ok()?;
        Some(Tensor::from_data(
            TensorData::new(self.data.clone(), shape),
            device,
        ))
    }

    /// The values of a burn tensor.
    pub fn from_tensor<const D: usize>(t: Tensor<D>) -> Self {
        let shape = t.dims().to_vec();
        let data = t
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .unwrap_or_default();
        Self { shape, data }
    }
}

/// A state dict: key to tensor, sorted by key.
pub type StateDict = BTreeMap<String, RawTensor>;

/// The values of `view` (tensor `name` of `path`), which must be F32.
///
/// # Errors
/// [`ActError::Weights`] naming `path` and `name` for another dtype.
pub(crate) fn f32_tensor(view: &TensorView<'_>, path: &Path, name: &str) -> Result<RawTensor> {
    if view.dtype() != Dtype::F32 {
        return Err(ActError::weights(
            path,
            format!("`{name}` is {:?}; only F32 is read", view.dtype()),
        ));
    }
    let data = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    Ok(RawTensor {
        shape: view.shape().to_vec(),
        data,
    })
}

/// Reads `path` (a safetensors file of f32 tensors).
///
/// # Errors
/// [`ActError::Io`] when it cannot be read, [`ActError::Weights`] when it does not parse or
/// holds a tensor of another dtype.
pub fn read_safetensors(path: &Path) -> Result<StateDict> {
    let bytes = std::fs::read(path).map_err(|e| ActError::io(path, e))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| ActError::weights(path, format!("not a safetensors file: {e}")))?;
    let mut out = StateDict::new();
    for (name, view) in st.tensors() {
        let raw = f32_tensor(&view, path, &name)?;
        out.insert(name, raw);
    }
    Ok(out)
}

/// Writes `dict` to `path` as safetensors (f32, little-endian, keys sorted).
///
/// # Errors
/// [`ActError::Weights`] when serialization fails, [`ActError::Io`] when writing does.
pub fn write_safetensors(dict: &StateDict, path: &Path) -> Result<()> {
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = dict
        .iter()
        .map(|(k, t)| {
            let b = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
            (k.clone(), b, t.shape.clone())
        })
        .collect();
    let mut views = Vec::with_capacity(bytes.len());
    for (k, b, shape) in &bytes {
        let view = TensorView::new(Dtype::F32, shape.clone(), b)
            .map_err(|e| ActError::weights(path, format!("`{k}`: {e}")))?;
        views.push((k.as_str(), view));
    }
    let out = safetensors::serialize(views, None)
        .map_err(|e| ActError::weights(path, format!("cannot serialize: {e}")))?;
    std::fs::write(path, out).map_err(|e| ActError::io(path, e))
}

fn linear(out: &mut Vec<(String, Vec<usize>)>, name: &str, d_in: usize, d_out: usize) {
    out.push((format!("{name}.weight"), vec![d_out, d_in]));
    out.push((format!("{name}.bias"), vec![d_out]));
}

fn layer_norm(out: &mut Vec<(String, Vec<usize>)>, name: &str, d: usize) {
    out.push((format!("{name}.weight"), vec![d]));
    out.push((format!("{name}.bias"), vec![d]));
}

fn attention(out: &mut Vec<(String, Vec<usize>)>, name: &str, d: usize) {
    out.push((format!("{name}.in_proj_weight"), vec![3 * d, d]));
    out.push((format!("{name}.in_proj_bias"), vec![3 * d]));
    linear(out, &format!("{name}.out_proj"), d, d);
}

fn batch_norm(out: &mut Vec<(String, Vec<usize>)>, name: &str, c: usize) {
    for buffer in ["weight", "bias", "running_mean", "running_var"] {
        out.push((format!("{name}.{buffer}"), vec![c]));
    }
}

fn backbone_keys(out: &mut Vec<(String, Vec<usize>)>) {
    let p = "model.backbone";
    out.push((format!("{p}.conv1.weight"), vec![64, 3, 7, 7]));
    batch_norm(out, &format!("{p}.bn1"), 64);
    let mut c_in = 64;
    for (layer, c) in [(1, 64), (2, 128), (3, 256), (4, 512)] {
        for block in 0..2 {
            let b = format!("{p}.layer{layer}.{block}");
            let first_in = if block == 0 { c_in } else { c };
            out.push((format!("{b}.conv1.weight"), vec![c, first_in, 3, 3]));
            batch_norm(out, &format!("{b}.bn1"), c);
            out.push((format!("{b}.conv2.weight"), vec![c, c, 3, 3]));
            batch_norm(out, &format!("{b}.bn2"), c);
            if block == 0 && layer > 1 {
                out.push((format!("{b}.downsample.0.weight"), vec![c, c_in, 1, 1]));
                batch_norm(out, &format!("{b}.downsample.1"), c);
            }
        }
        c_in = c;
    }
}

fn encoder_layer_keys(out: &mut Vec<(String, Vec<usize>)>, name: &str, c: &ActConfig) {
    let d = c.dim_model;
    attention(out, &format!("{name}.self_attn"), d);
    linear(out, &format!("{name}.linear1"), d, c.dim_feedforward);
    linear(out, &format!("{name}.linear2"), c.dim_feedforward, d);
    layer_norm(out, &format!("{name}.norm1"), d);
    layer_norm(out, &format!("{name}.norm2"), d);
}

fn vae_keys(out: &mut Vec<(String, Vec<usize>)>, c: &ActConfig) {
    let d = c.dim_model;
    for i in 0..c.n_vae_encoder_layers {
        encoder_layer_keys(out, &format!("model.vae_encoder.layers.{i}"), c);
    }
    if c.pre_norm {
        layer_norm(out, "model.vae_encoder.norm", d);
    }
    out.push(("model.vae_encoder_cls_embed.weight".to_string(), vec![1, d]));
    if let Some((_, s)) = c.state() {
        linear(out, "model.vae_encoder_robot_state_input_proj", s, d);
    }
    linear(out, "model.vae_encoder_action_input_proj", c.action().1, d);
    linear(
        out,
        "model.vae_encoder_latent_output_proj",
        d,
        2 * c.latent_dim,
    );
    let n = 1 + c.chunk_size + usize::from(c.state().is_some());
    out.push(("model.vae_encoder_pos_enc".to_string(), vec![1, n, d]));
}

/// Every key of LeRobot's ACT state dict for `c`, with its shape.
pub fn expected_keys(c: &ActConfig) -> Vec<(String, Vec<usize>)> {
    let d = c.dim_model;
    let mut out = Vec::new();
    if !c.cameras().is_empty() {
        backbone_keys(&mut out);
        out.push((
            "model.encoder_img_feat_input_proj.weight".into(),
            vec![d, 512, 1, 1],
        ));
        out.push(("model.encoder_img_feat_input_proj.bias".into(), vec![d]));
    }
    if let Some((_, s)) = c.state() {
        linear(&mut out, "model.encoder_robot_state_input_proj", s, d);
    }
    if let Some((_, e)) = c.env_state() {
        linear(&mut out, "model.encoder_env_state_input_proj", e, d);
    }
    linear(&mut out, "model.encoder_latent_input_proj", c.latent_dim, d);
    out.push((
        "model.encoder_1d_feature_pos_embed.weight".into(),
        vec![c.n_1d_tokens(), d],
    ));
    for i in 0..c.n_encoder_layers {
        encoder_layer_keys(&mut out, &format!("model.encoder.layers.{i}"), c);
    }
    if c.pre_norm {
        layer_norm(&mut out, "model.encoder.norm", d);
    }
    for i in 0..c.n_decoder_layers {
        let name = format!("model.decoder.layers.{i}");
        attention(&mut out, &format!("{name}.self_attn"), d);
        attention(&mut out, &format!("{name}.multihead_attn"), d);
        linear(&mut out, &format!("{name}.linear1"), d, c.dim_feedforward);
        linear(&mut out, &format!("{name}.linear2"), c.dim_feedforward, d);
        for n in ["norm1", "norm2", "norm3"] {
            layer_norm(&mut out, &format!("{name}.{n}"), d);
        }
    }
    layer_norm(&mut out, "model.decoder.norm", d);
    out.push((
        "model.decoder_pos_embed.weight".into(),
        vec![c.chunk_size, d],
    ));
    linear(&mut out, "model.action_head", d, c.action().1);
    if c.use_vae {
        vae_keys(&mut out, c);
    }
    out
}

/// Checks that `dict` holds exactly the keys and shapes of [`expected_keys`].
///
/// # Errors
/// [`ActError::Weights`] naming `path` and listing missing, unexpected and misshapen keys.
pub fn check_keys(dict: &StateDict, c: &ActConfig, path: &Path) -> Result<()> {
    let expected = expected_keys(c);
    let mut missing = Vec::new();
    let mut misshapen = Vec::new();
    for (k, shape) in &expected {
        match dict.get(k) {
            None => missing.push(k.clone()),
            Some(t) if &t.shape != shape => {
                misshapen.push(format!("{k}: {:?} instead of {shape:?}", t.shape));
            }
            Some(t) if t.data.len() != shape.iter().product::<usize>() => {
                misshapen.push(format!("{k}: {} values", t.data.len()));
            }
            Some(_) => {}
        }
    }
    let known: std::collections::BTreeSet<&str> =
        expected.iter().map(|(k, _)| k.as_str()).collect();
    let unexpected: Vec<&String> = dict
        .keys()
        .filter(|k| !known.contains(k.as_str()))
        .collect();
    if missing.is_empty() && misshapen.is_empty() && unexpected.is_empty() {
        return Ok(());
    }
    Err(ActError::weights(
        path,
        format!(
            "does not match config.json: missing {missing:?}, unexpected {unexpected:?}, \
             misshapen {misshapen:?}"
        ),
    ))
}
