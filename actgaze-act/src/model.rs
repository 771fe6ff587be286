//! `Act`: LeRobot's `ACT` module (the `model.*` part of the state dict) at inference.

use burn::tensor::{Device, Tensor, TensorData};

use crate::backbone::ResNet18Backbone;
use crate::config::ActConfig;
use crate::error::{ActError, Result};
use crate::nn::{Conv2d, Linear, Loader, put};
use crate::transformer::{ActDecoder, ActEncoder, sinusoidal_2d};
use crate::weights::StateDict;

/// What the encoder saw and gave, for comparisons with LeRobot's intermediates.
#[derive(Debug, Clone)]
pub struct ActTrace {
    /// The backbone's map per camera, `[B, 512, h, w]`.
    pub backbone: Vec<Tensor<4>>,
    /// Encoder input tokens `[B, S, d]`.
    pub encoder_in_tokens: Tensor<3>,
    /// Their position embeddings `[S, d]`.
    pub encoder_in_pos_embed: Tensor<2>,
    /// Encoder output `[B, S, d]`.
    pub encoder_out: Tensor<3>,
    /// Decoder output after its final norm `[B, chunk, d]`.
    pub decoder_out: Tensor<3>,
    /// Per decoder layer, the cross-attention of the action queries to the encoder tokens,
    /// averaged over the heads, `[B, chunk, S]` (see [`ActTrace::image_attention`]).
    pub cross_attention: Vec<Tensor<3>>,
    /// The number of encoder tokens before the image tokens (latent, state, environment state).
    pub n_1d_tokens: usize,
    /// Each camera's feature grid `[h, w]`, in `input_features` order.
    pub feature_grids: Vec<[usize; 2]>,
    /// The normalized action chunk `[B, chunk, action_dim]`.
    pub actions: Tensor<3>,
}

impl ActTrace {
    /// The policy's own attention to the images: the last decoder layer's cross-attention
    /// averaged over heads and action queries, restricted to the image tokens and renormalized
    /// over them (all cameras together), split per camera: `[B, h * w]` per camera on its
    /// feature grid (row-major), the values of a sample summing to 1 over all cameras.
    /// Empty without cameras or decoder layers.
    pub fn image_attention(&self) -> Vec<Tensor<2>> {
        let Some(last) = self.cross_attention.last() else {
            return Vec::new();
        };
        if self.feature_grids.is_empty() {
            return Vec::new();
        }
        let [b, _, s] = last.dims();
        let per_token = last.clone().mean_dim(1).reshape([b, s]);
        let image = per_token.narrow(1, self.n_1d_tokens, s - self.n_1d_tokens);
        let image = image.clone() / image.sum_dim(1);
        let mut out = Vec::with_capacity(self.feature_grids.len());
        let mut at = 0;
        for [h, w] in &self.feature_grids {
            out.push(image.clone().narrow(1, at, h * w));
            at += h * w;
        }
        out
    }
}

/// LeRobot's `ACT` module.
#[derive(Debug, Clone)]
pub struct Act {
    /// The configuration it was built for.
    pub config: ActConfig,
    /// `model.backbone` (with image features).
    pub backbone: Option<ResNet18Backbone>,
    /// `model.encoder_img_feat_input_proj` (1x1, 512 -> d, bias).
    pub encoder_img_feat_input_proj: Option<Conv2d>,
    /// `model.encoder_robot_state_input_proj`.
    pub encoder_robot_state_input_proj: Option<Linear>,
    /// `model.encoder_env_state_input_proj`.
    pub encoder_env_state_input_proj: Option<Linear>,
    /// `model.encoder_latent_input_proj`.
    pub encoder_latent_input_proj: Linear,
    /// `model.encoder_1d_feature_pos_embed.weight` `[n_1d, d]`.
    pub encoder_1d_feature_pos_embed: Tensor<2>,
    /// `model.encoder`.
    pub encoder: ActEncoder,
    /// `model.decoder`.
    pub decoder: ActDecoder,
    /// `model.decoder_pos_embed.weight` `[chunk, d]`.
    pub decoder_pos_embed: Tensor<2>,
    /// `model.action_head`.
    pub action_head: Linear,
    /// The VAE encoder's tensors (`model.vae_encoder*`), unused at inference, kept as read.
    pub vae: StateDict,
}

impl Act {
    /// Builds it from a state dict already checked against `config`
    /// ([`crate::weights::check_keys`]).
    ///
    /// # Errors
    /// [`ActError::Weights`] naming `path` when a tensor is missing or of another rank.
    pub fn load(config: &ActConfig, l: &Loader) -> Result<Self> {
        let cameras = !config.cameras().is_empty();
        let opt_linear = |present: bool, name: &str| -> Result<Option<Linear>> {
            if present {
                Linear::load(l, name).map(Some)
            } else {
                Ok(None)
            }
        };
        Ok(Self {
            config: config.clone(),
            backbone: if cameras {
                Some(ResNet18Backbone::load(l, "model.backbone")?)
            } else {
                None
            },
            encoder_img_feat_input_proj: if cameras {
                Some(Conv2d::load(
                    l,
                    "model.encoder_img_feat_input_proj",
                    true,
                    1,
                    0,
                )?)
            } else {
                None
            },
            encoder_robot_state_input_proj: opt_linear(
                config.state().is_some(),
                "model.encoder_robot_state_input_proj",
            )?,
            encoder_env_state_input_proj: opt_linear(
                config.env_state().is_some(),
                "model.encoder_env_state_input_proj",
            )?,
            encoder_latent_input_proj: Linear::load(l, "model.encoder_latent_input_proj")?,
            encoder_1d_feature_pos_embed: l.get("model.encoder_1d_feature_pos_embed.weight")?,
            encoder: ActEncoder::load(l, "model.encoder", config, config.n_encoder_layers)?,
            decoder: ActDecoder::load(l, "model.decoder", config)?,
            decoder_pos_embed: l.get("model.decoder_pos_embed.weight")?,
            action_head: Linear::load(l, "model.action_head")?,
            vae: l
                .dict
                .iter()
                .filter(|(k, _)| k.starts_with("model.vae_encoder"))
                .map(|(k, v)| (k.clone(), v.clone()))
                .collect(),
        })
    }

    /// The state dict, with LeRobot's keys.
    pub fn state_dict(&self) -> StateDict {
        let mut out = self.vae.clone();
        if let Some(b) = &self.backbone {
            b.save("model.backbone", &mut out);
        }
        if let Some(p) = &self.encoder_img_feat_input_proj {
            p.save("model.encoder_img_feat_input_proj", &mut out);
        }
        if let Some(p) = &self.encoder_robot_state_input_proj {
            p.save("model.encoder_robot_state_input_proj", &mut out);
        }
        if let Some(p) = &self.encoder_env_state_input_proj {
            p.save("model.encoder_env_state_input_proj", &mut out);
        }
        self.encoder_latent_input_proj
            .save("model.encoder_latent_input_proj", &mut out);
        put(
            &mut out,
            "model.encoder_1d_feature_pos_embed.weight".into(),
            &self.encoder_1d_feature_pos_embed,
        );
        self.encoder.save("model.encoder", &mut out);
        self.decoder.save("model.decoder", &mut out);
        put(
            &mut out,
            "model.decoder_pos_embed.weight".into(),
            &self.decoder_pos_embed,
        );
        self.action_head.save("model.action_head", &mut out);
        out
    }

    fn device(&self) -> Device {
        self.decoder_pos_embed.device()
    }

    /// The encoder's tokens `[B, S, d]` and their positions `[S, d]`, with the backbone's maps.
    fn encoder_inputs(
        &self,
        images: &[Tensor<4>],
        state: Option<Tensor<2>>,
        env_state: Option<Tensor<2>>,
        batch: usize,
    ) -> Result<(Tensor<3>, Tensor<2>, Vec<Tensor<4>>)> {
        let c = &self.config;
        let d = c.dim_model;
        let device = self.device();
        let latent = Tensor::<2>::zeros([batch, c.latent_dim], &device);
        let mut tokens = vec![
            self.encoder_latent_input_proj
                .forward(latent)
                .unsqueeze_dim(1),
        ];
        let pairs = [
            (&self.encoder_robot_state_input_proj, state, "the state"),
            (
                &self.encoder_env_state_input_proj,
                env_state,
                "the environment state",
            ),
        ];
        for (proj, x, what) in pairs {
            match (proj, x) {
                (Some(p), Some(x)) => tokens.push(p.forward(x).unsqueeze_dim(1)),
                (None, None) => {}
                (Some(_), None) => return Err(ActError::Input(format!("{what} is missing"))),
                (None, Some(_)) => {
                    return Err(ActError::Input(format!("the config has no {what}")));
                }
            }
        }
        let mut pos = vec![self.encoder_1d_feature_pos_embed.clone()];
        let mut maps = Vec::with_capacity(images.len());
        if let (Some(backbone), Some(proj)) = (&self.backbone, &self.encoder_img_feat_input_proj) {
            for img in images {
                let map = backbone.forward(img.clone());
                let [_, _, h, w] = map.dims();
                let feat = proj.forward(map.clone()).reshape([batch, d, h * w]);
                tokens.push(feat.swap_dims(1, 2));
                let pe = TensorData::new(sinusoidal_2d(d, h, w), [d, h * w]);
                pos.push(Tensor::<2>::from_data(pe, &device).transpose());
                maps.push(map);
            }
        }
        Ok((Tensor::cat(tokens, 1), Tensor::cat(pos, 0), maps))
    }

    /// LeRobot's `ACT.forward` at inference (prior latent): normalized inputs to the normalized
    /// action chunk `[B, chunk, action_dim]`, with the intermediates.
    ///
    /// # Errors
    /// [`ActError::Input`] when the inputs do not fit the configuration.
    pub fn forward_traced(
        &self,
        images: &[Tensor<4>],
        state: Option<Tensor<2>>,
        env_state: Option<Tensor<2>>,
    ) -> Result<ActTrace> {
        let cams = self.config.cameras_for(images.len())?;
        let batch = images
            .first()
            .map(|i| i.dims()[0])
            .or_else(|| state.as_ref().map(|s| s.dims()[0]))
            .or_else(|| env_state.as_ref().map(|s| s.dims()[0]))
            .ok_or_else(|| ActError::Input("no inputs".into()))?;
        for (img, (name, [h, w])) in images.iter().zip(&cams) {
            if img.dims() != [batch, 3, *h, *w] {
                return Err(ActError::Input(format!(
                    "{name} is {:?}; expected [{batch}, 3, {h}, {w}]",
                    img.dims()
                )));
            }
        }
        let (tokens, pos, backbone) = self.encoder_inputs(images, state, env_state, batch)?;
        let [_, s, d] = tokens.dims();
        let enc_pos = pos.clone().unsqueeze_dim::<3>(0).expand([batch, s, d]);
        let encoder_out = self.encoder.forward(tokens.clone(), &enc_pos);
        let chunk = self.config.chunk_size;
        let dpos = self
            .decoder_pos_embed
            .clone()
            .unsqueeze_dim::<3>(0)
            .expand([batch, chunk, d]);
        let x = Tensor::<3>::zeros([batch, chunk, d], &self.device());
        let (decoder_out, cross_attention) = self.decoder.forward(x, &encoder_out, &dpos, &enc_pos);
        let actions = self.action_head.forward(decoder_out.clone());
        let feature_grids = backbone
            .iter()
            .map(|m| {
                let [_, _, h, w] = m.dims();
                [h, w]
            })
            .collect();
        Ok(ActTrace {
            cross_attention,
            n_1d_tokens: s - feature_grids_len(&backbone),
            backbone,
            encoder_in_tokens: tokens,
            encoder_in_pos_embed: pos,
            encoder_out,
            decoder_out,
            feature_grids,
            actions,
        })
    }
}

/// The number of image tokens of the backbone's maps.
fn feature_grids_len(maps: &[Tensor<4>]) -> usize {
    maps.iter()
        .map(|m| {
            let [_, _, h, w] = m.dims();
            h * w
        })
        .sum()
}
