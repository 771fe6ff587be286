//! The error type of `actgaze-vision`.

/// Everything the vision encoder rejects at its public entry points.
#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    /// An image side that the 16x16 patch grid cannot tile.
    #[error(
        "image side {side} (`image_side`) is not a positive multiple of 16 (the patch grid is \
         always 16x16)"
    )]
    ImageSide {
        /// The rejected side in pixels.
        side: usize,
    },
    /// A configuration value that cannot build an encoder.
    #[error("invalid vision config field `{field}`: {reason}")]
    Config {
        /// The field, e.g. `heads`.
        field: &'static str,
        /// Why it is rejected.
        reason: String,
    },
    /// A tensor whose shape does not match what the encoder was built for.
    #[error("shape mismatch in {what}: expected {expected}, got {got}")]
    Shape {
        /// Which argument.
        what: &'static str,
        /// The expected shape.
        expected: String,
        /// The shape that arrived.
        got: String,
    },
    /// A view index outside the views the encoder has embeddings for.
    #[error("view index {view} is out of range (the encoder has {views} view embeddings)")]
    ViewIndex {
        /// The offending view.
        view: usize,
        /// The number of views.
        views: usize,
    },
}

impl VisionError {
    pub(crate) fn shape(
        what: &'static str,
        expected: impl ToString,
        got: impl std::fmt::Debug,
    ) -> Self {
        VisionError::Shape {
            what,
            expected: expected.to_string(),
            got: format!("{got:?}"),
        }
    }
}

/// Result alias of this crate.
pub type Result<T, E = VisionError> = std::result::Result<T, E>;
