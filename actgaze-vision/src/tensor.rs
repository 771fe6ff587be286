//! Reading a tensor's values back, the one helper every crate above this one uses for it.

use burn::tensor::Tensor;

/// The values of an f32 tensor, in row-major order (a sync with the device).
///
/// # Panics
/// When the tensor does not hold f32 values (every float tensor of the workspace does).
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.try_into_vec_as::<f32>().expect("an f32 tensor")
}
