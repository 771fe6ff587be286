//! Pure data and math of ActGaze, with no deep-learning framework: the 16x16 patch grid and its
//! view-major index, candidate regions, multi-view image buffers and the two counterfactual
//! interventions (camera mask, region blur), the normalizations that turn relevance responses
//! `r_t(S)` into distributions `q_{t,v}` and camera weights `w_{t,v}`, the Ground-Truth Alignment
//! Score `S_GT`, per-dimension state/action normalizers, the noise model of an external object
//! detector on exact boxes ([`detector`]), the experiment configuration, the run-directory
//! layout and its lock ([`lock::DirLock`]: one job per output directory), training stages and
//! Stage I's convergence check shared by training and evaluation, and the one file-I/O error of the workspace ([`IoError`], in [`io`]) with the checkpoint files'
//! shared checks ([`checkpoint`]).
//!
//! Architecture invariant: this crate depends on no other actgaze crate and never on burn. The
//! pure-Rust functions here are the reference that tensor implementations are tested against.
//!
//! ```
//! use actgaze_core::{CandidateSet, Intervention, MaskFill, MultiViewImage};
//! use actgaze_core::relevance_norm::{relevance_to_distribution, RelevanceNorm};
//!
//! let mut image = MultiViewImage::zeros(3, 64)?;          // [views, 3, 64, 64]
//! let candidates = CandidateSet::new(2, 2)?;               // 64 blocks of 2x2 patches per view
//! let block = candidates.as_slice()[10];
//! image.apply(&Intervention::BlurRegion { view: 1, candidate: block, sigma: 4.0 })?;
//! image.apply(&Intervention::MaskView { view: 0, fill: MaskFill::Zero })?;
//!
//! // r_t(S) for K = 2 candidates -> q_{t,v}
//! let q = relevance_to_distribution(&[0.03, 0.01], RelevanceNorm::default());
//! assert!((q[0] - 0.75).abs() < 1e-6);
//! # Ok::<(), actgaze_core::CoreError>(())
//! ```

pub mod candidates;
pub mod checkpoint;
pub mod config;
pub mod convergence;
pub mod detector;
pub mod error;
pub mod grid;
pub mod image;
pub mod io;
pub mod lock;
pub mod normalizer;
pub mod relevance_norm;
pub mod run;
pub mod sgt;
pub mod stage;
pub mod teacher;

pub use candidates::{Candidate, CandidateSet};
pub use config::{Condition, ExperimentConfig, TaskName};
pub use detector::{DetectorNoise, NormBox, box_iou};
pub use error::{CoreError, Result};
pub use grid::{GRID, PATCHES_PER_VIEW, PatchGrid, PatchIndex};
pub use image::{Intervention, MaskFill, MultiViewImage};
pub use io::IoError;
pub use normalizer::{NormKind, NormStats, Normalizer};
pub use sgt::PixelBox;
pub use stage::Stage;
