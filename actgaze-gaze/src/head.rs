//! The gaze head `G_phi`: an MLP applied to every vision token, concatenated with a context
//! vector (pooled instruction and state embedding) and a learned view embedding, giving one
//! logit per patch; `g_hat` is the softmax of the logits jointly over all views and patches.
//!
//! The first layer of the MLP over the concatenation `[token; context; one_hot(view)]` is
//! computed in its factored form `W_t token + W_c context + e_view + b` (identical to a linear
//! layer over the concatenation, with `e_view = W_v one_hot(view)` the learned view embedding),
//! so the context is projected once per frame rather than once per patch.

use actgaze_core::PATCHES_PER_VIEW;
use actgaze_core::config::GazeConfig;
use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Initializer, Linear, LinearConfig};
use burn::tensor::activation::gelu;
use burn::tensor::{Bool, Device, Tensor};

use crate::error::{GazeError, Result};
use crate::map::gaze_map;

/// Configuration of a [`GazeHead`].
#[derive(Config, Debug, PartialEq)]
pub struct GazeHeadConfig {
    /// Width of the vision tokens the head reads (the ViT's `d_model`).
    pub d_model: usize,
    /// Width of the context vector (pooled instruction and state embedding of the policy).
    pub context_dim: usize,
    /// Camera views; the head has one learned view embedding per view.
    pub views: usize,
    /// Width of every hidden layer.
    #[config(default = 128)]
    pub hidden: usize,
    /// Hidden layers of the MLP (at least 1): the first reads the concatenation, the others are
    /// `hidden -> hidden`; a `hidden -> 1` output layer follows. GELU after every hidden layer.
    #[config(default = 2)]
    pub hidden_layers: usize,
    /// Initialize the output layer to zero, so that an untrained head predicts the uniform map
    /// (and, in the "without counterfactual supervision" ablation, starts as the identity
    /// modulation of the tokens).
    #[config(default = true)]
    pub zero_init_output: bool,
}

impl GazeHeadConfig {
    /// The head described by the experiment's `[gaze]` section (`hidden`, `hidden_layers`), for
    /// tokens of width `d_model`, a context of width `context_dim` and `views` cameras.
    pub fn from_core(gaze: &GazeConfig, d_model: usize, context_dim: usize, views: usize) -> Self {
        GazeHeadConfig::new(d_model, context_dim, views)
            .with_hidden(gaze.hidden)
            .with_hidden_layers(gaze.hidden_layers)
    }

    /// Rejects configurations that cannot build a head.
    ///
    /// # Errors
    /// [`GazeError::Config`] naming the first field that is 0.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("d_model", self.d_model),
            ("context_dim", self.context_dim),
            ("views", self.views),
            ("hidden", self.hidden),
            ("hidden_layers", self.hidden_layers),
        ];
        match positive.into_iter().find(|(_, v)| *v == 0) {
            Some((field, _)) => Err(GazeError::config(field, "must be > 0")),
            None => Ok(()),
        }
    }

    /// Builds the head with freshly initialized weights (from the device's RNG).
    ///
    /// # Errors
    /// See [`GazeHeadConfig::validate`].
    pub fn init(&self, device: &Device) -> Result<GazeHead> {
        self.validate()?;
        let h = self.hidden;
        let out = LinearConfig::new(h, 1);
        let out = if self.zero_init_output {
            out.with_initializer(Initializer::Zeros)
        } else {
            out
        };
        Ok(GazeHead {
            token_in: LinearConfig::new(self.d_model, h).init(device),
            context_in: LinearConfig::new(self.context_dim, h)
                .with_bias(false)
                .init(device),
            view_embed: Initializer::Normal {
                mean: 0.0,
                std: 0.02,
            }
            .init([self.views, h], device),
            hidden: (1..self.hidden_layers)
                .map(|_| LinearConfig::new(h, h).init(device))
                .collect(),
            out: out.init(device),
            config: self.clone(),
        })
    }
}

/// The inputs of [`GazeHead::forward`].
#[derive(Debug, Clone)]
pub struct GazeInput {
    /// Vision tokens of the frozen policy, `[batch, views * 256, d_model]`, view-major.
    pub tokens: Tensor<3>,
    /// Context vector (pooled instruction and state embedding), `[batch, context_dim]`.
    pub context: Tensor<2>,
    /// Which cameras are present, `[batch, views]`; `None` = all.
    pub valid_views: Option<Tensor<2, Bool>>,
}

impl GazeInput {
    /// Inputs with every view valid.
    pub fn new(tokens: Tensor<3>, context: Tensor<2>) -> Self {
        GazeInput {
            tokens,
            context,
            valid_views: None,
        }
    }

    /// The same inputs with a validity mask `[batch, views]`.
    pub fn with_valid_views(mut self, valid_views: Tensor<2, Bool>) -> Self {
        self.valid_views = Some(valid_views);
        self
    }
}

/// The outputs of [`GazeHead::forward`].
#[derive(Debug, Clone)]
pub struct GazeOutput {
    /// Raw patch logits, `[batch, views * 256]`, not masked (candidate scores are computed from
    /// these; missing views are excluded through `g_hat` and the weights `w`).
    pub logits: Tensor<2>,
    /// The gaze map `g_hat`: softmax of the logits jointly over all valid patches of all views,
    /// `[batch, views * 256]`, zero on missing views.
    pub g_hat: Tensor<2>,
}

/// The gaze head `G_phi` (see the module docs). Built by [`GazeHeadConfig::init`].
#[derive(Module, Debug)]
pub struct GazeHead {
    /// First layer, token part: `d_model -> hidden`.
    token_in: Linear,
    /// First layer, context part: `context_dim -> hidden` (no bias; the token part has it).
    context_in: Linear,
    /// First layer, view part: the learned view embedding, `[views, hidden]`.
    view_embed: Param<Tensor<2>>,
    /// Further hidden layers, `hidden -> hidden`.
    hidden: Vec<Linear>,
    /// Output layer, `hidden -> 1`.
    out: Linear,
    #[module(skip)]
    config: GazeHeadConfig,
}

impl GazeHead {
    /// The configuration the head was built from (saved beside its weights).
    pub fn config(&self) -> &GazeHeadConfig {
        &self.config
    }

    /// Patch logits and the gaze map from **detached** tokens and context: no gradient flows
    /// back into the policy that produced them (Stage II trains the head alone). Use
    /// [`GazeHead::forward_attached`] where gradients must reach the inputs.
    ///
    /// # Shapes
    /// - `input.tokens`: `[batch, views * 256, d_model]`, view-major
    /// - `input.context`: `[batch, context_dim]`
    /// - `input.valid_views`: `[batch, views]`, optional
    /// - `output.logits`, `output.g_hat`: `[batch, views * 256]`
    ///
    /// # Errors
    /// [`GazeError::Shape`] when an input does not match the configuration or the others.
    pub fn forward(&self, input: GazeInput) -> Result<GazeOutput> {
        let GazeInput {
            tokens,
            context,
            valid_views,
        } = input;
        self.forward_attached(GazeInput {
            tokens: tokens.detach(),
            context: context.detach(),
            valid_views,
        })
    }

    /// As [`GazeHead::forward`], without detaching the inputs.
    ///
    /// # Shapes
    /// As [`GazeHead::forward`].
    ///
    /// # Errors
    /// As [`GazeHead::forward`].
    pub fn forward_attached(&self, input: GazeInput) -> Result<GazeOutput> {
        let GazeInput {
            tokens,
            context,
            valid_views,
        } = input;
        let c = &self.config;
        let [b, n, d] = tokens.dims();
        if b == 0 || n != c.views * PATCHES_PER_VIEW || d != c.d_model {
            return Err(GazeError::shape(
                "tokens",
                format!(
                    "[batch >= 1, {}, {}]",
                    c.views * PATCHES_PER_VIEW,
                    c.d_model
                ),
                tokens.dims(),
            ));
        }
        if context.dims() != [b, c.context_dim] {
            return Err(GazeError::shape(
                "context",
                format!("[{b}, {}]", c.context_dim),
                context.dims(),
            ));
        }
        let h = c.hidden;
        // [views, hidden] -> [1, views * 256, hidden]: every patch of view v gets e_v.
        let view = self
            .view_embed
            .val()
            .unsqueeze_dim::<3>(1)
            .expand([c.views, PATCHES_PER_VIEW, h])
            .reshape([1, n, h]);
        let ctx = self.context_in.forward(context).unsqueeze_dim::<3>(1); // [b, 1, hidden]
        let mut x = gelu(self.token_in.forward(tokens) + ctx + view);
        for layer in &self.hidden {
            x = gelu(layer.forward(x));
        }
        let logits = self.out.forward(x).reshape([b, n]);
        let g_hat = gaze_map(logits.clone(), valid_views)?;
        Ok(GazeOutput { logits, g_hat })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn config() -> GazeHeadConfig {
        GazeHeadConfig::new(8, 4, 2).with_hidden(16)
    }

    #[test]
    fn shapes_and_an_untrained_head_gives_the_uniform_map() {
        let device = Device::flex();
        let head = config().init(&device).expect("valid");
        let tokens = Tensor::<3>::random([3, 512, 8], Distribution::Normal(0.0, 1.0), &device);
        let context = Tensor::<2>::random([3, 4], Distribution::Normal(0.0, 1.0), &device);
        let out = head
            .forward(GazeInput::new(tokens, context))
            .expect("shapes");
        assert_eq!(out.logits.dims(), [3, 512]);
        let g: Vec<f32> = out.g_hat.try_into_vec_as::<f32>().expect("f32");
        assert!(
            g.iter().all(|&x| (x - 1.0 / 512.0).abs() < 1e-9),
            "zero-initialized output"
        );
    }

    #[test]
    fn the_map_depends_on_tokens_context_and_view() {
        let device = Device::flex();
        let head = config()
            .with_zero_init_output(false)
            .init(&device)
            .expect("valid");
        let tokens = Tensor::<3>::random([1, 512, 8], Distribution::Normal(0.0, 1.0), &device);
        let context = Tensor::<2>::random([1, 4], Distribution::Normal(0.0, 1.0), &device);
        let logits = |t: Tensor<3>, c: Tensor<2>| -> Vec<f32> {
            let out = head.forward(GazeInput::new(t, c)).expect("shapes");
            out.logits.try_into_vec_as::<f32>().expect("f32")
        };
        let base = logits(tokens.clone(), context.clone());
        let other_context = logits(tokens.clone(), context.clone().add_scalar(1.0));
        assert!(
            base.iter()
                .zip(&other_context)
                .any(|(a, b)| (a - b).abs() > 1e-5)
        );
        // The same token in view 0 and view 1 gets different logits (view embedding).
        let same = tokens.clone().narrow(1, 0, 256).repeat_dim(1, 2);
        let l = logits(same, context);
        assert!((0..256).any(|p| (l[p] - l[256 + p]).abs() > 1e-7));
    }

    #[test]
    fn forward_detaches_and_forward_attached_does_not() {
        let device = Device::flex().autodiff();
        let head = config()
            .with_zero_init_output(false)
            .init(&device)
            .expect("valid");
        let tokens = Tensor::<3>::random([1, 512, 8], Distribution::Normal(0.0, 1.0), &device)
            .require_grad();
        let context = Tensor::<2>::zeros([1, 4], &device);
        let out = head
            .forward(GazeInput::new(tokens.clone(), context.clone()))
            .expect("shapes");
        let grads = out.logits.square().sum().backward();
        assert!(
            tokens.grad(&grads).is_none(),
            "forward must detach the tokens"
        );
        let out = head
            .forward_attached(GazeInput::new(tokens.clone(), context))
            .expect("shapes");
        let grads = out.logits.square().sum().backward();
        assert!(tokens.grad(&grads).is_some());
    }

    #[test]
    fn bad_configs_and_shapes_are_rejected() {
        let device = Device::flex();
        let err = config()
            .with_hidden_layers(0)
            .init(&device)
            .expect_err("0 layers");
        assert!(
            matches!(
                err,
                GazeError::Config {
                    field: "hidden_layers",
                    ..
                }
            ),
            "{err}"
        );
        let head = config().init(&device).expect("valid");
        let t = Tensor::<3>::zeros([1, 768, 8], &device);
        let c = Tensor::<2>::zeros([1, 4], &device);
        let err = head
            .forward(GazeInput::new(t, c.clone()))
            .expect_err("3 views");
        assert!(
            matches!(err, GazeError::Shape { what: "tokens", .. }),
            "{err}"
        );
        let t = Tensor::<3>::zeros([1, 512, 8], &device);
        let err = head
            .forward(GazeInput::new(t, Tensor::zeros([2, 4], &device)))
            .expect_err("batch");
        assert!(
            matches!(
                err,
                GazeError::Shape {
                    what: "context",
                    ..
                }
            ),
            "{err}"
        );
    }

    #[test]
    fn from_core_takes_the_gaze_section() {
        let gaze = GazeConfig {
            hidden: 32,
            hidden_layers: 3,
            ..GazeConfig::default()
        };
        let c = GazeHeadConfig::from_core(&gaze, 64, 48, 3);
        assert_eq!(
            (c.hidden, c.hidden_layers, c.d_model, c.context_dim, c.views),
            (32, 3, 64, 48, 3)
        );
    }
}
