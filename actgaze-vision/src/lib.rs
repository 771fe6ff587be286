//! The ViT vision encoder of ActGaze policies (burn): patch embedding on the fixed 16x16 patch
//! grid (patch side = image side / 16) by a small convolutional stem ([`stem`], the default) or a
//! linear map of each flattened patch (`vision.stem = "linear"`), a learned 2-D position
//! embedding, a learned view embedding, and pre-norm transformer blocks with fused attention,
//! LayerNorm and GELU ([`fused`]: one op with its own backward each on burn-flex). The weights
//! are shared
//! across camera views and every view is encoded independently, so Stage II can recompute the
//! tokens of the one view an intervention touches ([`Vit::encode_views`], [`splice_view`]) and
//! reuse the rest.
//!
//! Main types: [`VitConfig`] (built from `actgaze_core::config::VisionConfig` with
//! [`VitConfig::from_core`]), [`Vit`], [`ConvStem`], [`Block`] (also used by the policy's prefix
//! layers) and [`VisionError`]. Vision tokens are `[batch, views * 256, d_model]` in view-major order
//! (index `v * 256 + row * 16 + col`, as `actgaze_core::PatchIndex::flat`).
//!
//! Architecture invariant: this crate imports only `actgaze-core` (and burn); it knows nothing
//! of policies, gaze heads or training.
//!
//! ```
//! use actgaze_vision::VitConfig;
//! use burn::tensor::{Device, Distribution, Tensor};
//!
//! let device = Device::flex();
//! let vit = VitConfig::new(32, 2).with_d_model(16).with_layers(1).init(&device)?;
//! let images = Tensor::<5>::random([1, 2, 3, 32, 32], Distribution::Uniform(0.0, 1.0), &device);
//! let tokens = vit.forward(images)?;
//! assert_eq!(tokens.dims(), [1, 2 * 256, 16]);
//! assert!(VitConfig::new(60, 2).init(&device).is_err()); // 60 is not a multiple of 16
//! # Ok::<(), actgaze_vision::VisionError>(())
//! ```

pub mod attention;
pub mod block;
pub mod encoder;
pub mod error;
pub mod fused;
pub mod stem;
pub mod tensor;

pub use attention::{MASKED_SCORE, attention, softmax};
pub use block::{Block, BlockConfig};
pub use encoder::{Vit, VitConfig, sincos_table, splice_view};
pub use error::{Result, VisionError};
pub use fused::{Kernels, gelu, layer_norm};
pub use stem::{ConvStem, ConvStemConfig, StemLayer};
pub use tensor::{init_seeded, to_run_device, to_vec};
