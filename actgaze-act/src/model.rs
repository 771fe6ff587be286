//! `Act`: LeRobot's `ACT` module (the `model.*` part of the state dict): its forward at inference
//! (prior latent) and in training mode (the VAE encoder's posterior sample).

use burn::tensor::{Bool, Device, Tensor, TensorData};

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
    /// The VAE encoder (`model.vae_encoder*`), when the config has `use_vae`; only the
    /// training forward ([`Act::forward_train`]) runs it.
    pub vae: Option<ActVaeEncoder>,
}

/// The VAE encoder of LeRobot's `ACT` (its `vae_encoder*` modules): from the robot state and
/// the target action chunk, the parameters of the latent's posterior.
#[derive(Debug, Clone)]
pub struct ActVaeEncoder {
    /// `model.vae_encoder` (an `ACTEncoder` with `n_vae_encoder_layers` layers).
    pub encoder: ActEncoder,
    /// `model.vae_encoder_cls_embed.weight` `[1, d]`.
    pub cls_embed: Tensor<2>,
    /// `model.vae_encoder_robot_state_input_proj` (when the config has a state).
    pub robot_state_input_proj: Option<Linear>,
    /// `model.vae_encoder_action_input_proj`.
    pub action_input_proj: Linear,
    /// `model.vae_encoder_latent_output_proj` (`d -> 2 * latent_dim`: mu, then log sigma^2).
    pub latent_output_proj: Linear,
    /// The buffer `model.vae_encoder_pos_enc` `[1, S, d]`, `S = 1 (+1 state) + chunk`: fixed
    /// (LeRobot's `create_sinusoidal_pos_embedding`), never trained.
    pub pos_enc: Tensor<3>,
    /// `latent_dim`.
    pub latent_dim: usize,
}

impl ActVaeEncoder {
    /// Loads it from `model.vae_encoder*`.
    ///
    /// # Errors
    /// When a tensor is missing.
    pub fn load(config: &ActConfig, l: &Loader) -> Result<Self> {
        Ok(Self {
            encoder: ActEncoder::load(l, "model.vae_encoder", config, config.n_vae_encoder_layers)?,
            cls_embed: l.get("model.vae_encoder_cls_embed.weight")?,
            robot_state_input_proj: if config.state().is_some() {
                Some(Linear::load(l, "model.vae_encoder_robot_state_input_proj")?)
            } else {
                None
            },
            action_input_proj: Linear::load(l, "model.vae_encoder_action_input_proj")?,
            latent_output_proj: Linear::load(l, "model.vae_encoder_latent_output_proj")?,
            pos_enc: l.get("model.vae_encoder_pos_enc")?,
            latent_dim: config.latent_dim,
        })
    }

    /// Saves under LeRobot's keys.
    pub fn save(&self, out: &mut StateDict) {
        self.encoder.save("model.vae_encoder", out);
        put(
            out,
            "model.vae_encoder_cls_embed.weight".into(),
            &self.cls_embed,
        );
        if let Some(p) = &self.robot_state_input_proj {
            p.save("model.vae_encoder_robot_state_input_proj", out);
        }
        self.action_input_proj
            .save("model.vae_encoder_action_input_proj", out);
        self.latent_output_proj
            .save("model.vae_encoder_latent_output_proj", out);
        put(out, "model.vae_encoder_pos_enc".into(), &self.pos_enc);
    }

    /// The VAE branch of LeRobot's `ACT.forward` in training mode: the tokens
    /// `[cls, state?, action_1..chunk]` (each projected to `d`) with the fixed position
    /// encoding, the encoder over them with the key padding mask `[false, false?, is_pad]`, the
    /// class token's output projected to `(mu, log_sigma_x2)`, each `[B, latent_dim]`.
    /// `actions` is the normalized target chunk `[B, chunk, action_dim]`, `is_pad` `[B, chunk]`
    /// (`true` = padded; `None`: nothing padded).
    ///
    /// # Errors
    /// [`ActError::Input`] when the state is missing or not expected, or shapes differ.
    pub fn forward(
        &self,
        state: Option<Tensor<2>>,
        actions: Tensor<3>,
        is_pad: Option<&Tensor<2, Bool>>,
    ) -> Result<(Tensor<2>, Tensor<2>)> {
        let [b, chunk, _] = actions.dims();
        let [_, s_pos, d] = self.pos_enc.dims();
        let cls = self
            .cls_embed
            .clone()
            .unsqueeze_dim::<3>(0)
            .expand([b, 1, d]);
        let mut tokens = vec![cls];
        match (&self.robot_state_input_proj, state) {
            (Some(p), Some(x)) => tokens.push(p.forward(x).unsqueeze_dim(1)),
            (None, None) => {}
            (Some(_), None) => return Err(ActError::Input("the state is missing".into())),
            (None, Some(_)) => return Err(ActError::Input("the config has no state".into())),
        }
        let n_front = tokens.len();
        tokens.push(self.action_input_proj.forward(actions));
        if n_front + chunk != s_pos {
            return Err(ActError::Input(format!(
                "{chunk} actions; the VAE encoder takes {}",
                s_pos - n_front
            )));
        }
        let x = Tensor::cat(tokens, 1);
        let device = x.device();
        let pos = self.pos_enc.clone().expand([b, s_pos, d]);
        let mask = match is_pad {
            Some(pad) => {
                if pad.dims() != [b, chunk] {
                    return Err(ActError::Input(format!(
                        "action_is_pad {:?} for a chunk of {:?}",
                        pad.dims(),
                        [b, chunk]
                    )));
                }
                let front = Tensor::<2, Bool>::from_data(
                    TensorData::new(vec![false; b * n_front], [b, n_front]),
                    &device,
                );
                Some(Tensor::cat(vec![front, pad.clone()], 1))
            }
            None => None,
        };
        let out = self.encoder.forward_masked(x, &pos, mask.as_ref());
        let cls_out = out.narrow(1, 0, 1).reshape([b, d]);
        let params = self.latent_output_proj.forward(cls_out);
        let l = self.latent_dim;
        Ok((params.clone().narrow(1, 0, l), params.narrow(1, l, l)))
    }
}

/// What [`Act::forward_train`] gives: the trace of the main network, and the posterior's
/// parameters (`None` without the VAE).
#[derive(Debug, Clone)]
pub struct ActTrainOutput {
    /// The main network's intermediates; `actions` is the predicted normalized chunk.
    pub trace: ActTrace,
    /// `mu` `[B, latent_dim]`.
    pub mu: Option<Tensor<2>>,
    /// `log_sigma_x2` (log of sigma squared) `[B, latent_dim]`.
    pub log_sigma_x2: Option<Tensor<2>>,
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
            vae: if config.use_vae {
                Some(ActVaeEncoder::load(config, l)?)
            } else {
                None
            },
        })
    }

    /// The state dict, with LeRobot's keys.
    pub fn state_dict(&self) -> StateDict {
        let mut out = StateDict::new();
        if let Some(v) = &self.vae {
            v.save(&mut out);
        }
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
        latent: Tensor<2>,
    ) -> Result<(Tensor<3>, Tensor<2>, Vec<Tensor<4>>)> {
        let c = &self.config;
        let d = c.dim_model;
        let device = self.device();
        let batch = latent.dims()[0];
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
        let batch = Self::batch_of(images, state.as_ref(), env_state.as_ref())?;
        let latent = Tensor::<2>::zeros([batch, self.config.latent_dim], &self.device());
        self.forward_latent(images, state, env_state, latent)
    }

    fn batch_of(
        images: &[Tensor<4>],
        state: Option<&Tensor<2>>,
        env_state: Option<&Tensor<2>>,
    ) -> Result<usize> {
        images
            .first()
            .map(|i| i.dims()[0])
            .or_else(|| state.map(|s| s.dims()[0]))
            .or_else(|| env_state.map(|s| s.dims()[0]))
            .ok_or_else(|| ActError::Input("no inputs".into()))
    }

    /// LeRobot's `ACT.forward` in training mode (`model.train()`, actions given) with dropout
    /// off: with the VAE, its encoder gives `(mu, log_sigma_x2)` from the state and the target
    /// chunk `actions` (normalized, `[B, chunk, action_dim]`, `is_pad` `[B, chunk]`), and the
    /// latent is the reparametrized sample `mu + exp(log_sigma_x2 / 2) * eps`, `eps`
    /// `[B, latent_dim]` given by the caller (LeRobot draws it with `torch.randn_like`); the
    /// main network then runs on that latent. Without the VAE the latent is zeros and `eps`
    /// is ignored.
    ///
    /// LeRobot trains with dropout (`dropout`, 0.1 by default) in every transformer layer; it is
    /// not applied here (the same as LeRobot's model with its dropout modules at `p = 0`).
    ///
    /// # Errors
    /// [`ActError::Input`] when the inputs do not fit the configuration.
    pub fn forward_train(
        &self,
        images: &[Tensor<4>],
        state: Option<Tensor<2>>,
        env_state: Option<Tensor<2>>,
        actions: Tensor<3>,
        is_pad: Option<&Tensor<2, Bool>>,
        eps: Tensor<2>,
    ) -> Result<ActTrainOutput> {
        let batch = Self::batch_of(images, state.as_ref(), env_state.as_ref())?;
        let (latent, mu, log_sigma_x2) = match &self.vae {
            Some(vae) => {
                let (mu, lv) = vae.forward(state.clone(), actions, is_pad)?;
                if eps.dims() != mu.dims() {
                    return Err(ActError::Input(format!(
                        "eps {:?} for a latent of {:?}",
                        eps.dims(),
                        mu.dims()
                    )));
                }
                let latent = mu.clone() + (lv.clone() / 2.0).exp() * eps;
                (latent, Some(mu), Some(lv))
            }
            None => (
                Tensor::<2>::zeros([batch, self.config.latent_dim], &self.device()),
                None,
                None,
            ),
        };
        let trace = self.forward_latent(images, state, env_state, latent)?;
        Ok(ActTrainOutput {
            trace,
            mu,
            log_sigma_x2,
        })
    }

    /// The main network on a given latent `[B, latent_dim]`.
    fn forward_latent(
        &self,
        images: &[Tensor<4>],
        state: Option<Tensor<2>>,
        env_state: Option<Tensor<2>>,
        latent: Tensor<2>,
    ) -> Result<ActTrace> {
        let batch = latent.dims()[0];
        let cams = self.config.cameras_for(images.len())?;
        for (img, (name, [h, w])) in images.iter().zip(&cams) {
            if img.dims() != [batch, 3, *h, *w] {
                return Err(ActError::Input(format!(
                    "{name} is {:?}; expected [{batch}, 3, {h}, {w}]",
                    img.dims()
                )));
            }
        }
        let (tokens, pos, backbone) = self.encoder_inputs(images, state, env_state, latent)?;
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
