//! Helpers every crate above this one uses: reading a tensor's values back, and drawing a
//! network's initial weights so that every backend starts from the same ones.

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};

/// The values of an f32 tensor, in row-major order (a sync with the device).
///
/// # Panics
/// When the tensor does not hold f32 values (every float tensor of the workspace does).
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.try_into_vec_as::<f32>().expect("an f32 tensor")
}

/// The device to build a network on for a run on `device`, its random generator seeded with
/// `seed`: burn-flex (with autodiff when `device` has it), whatever `device` is. Each backend
/// has its own generator, so weights drawn on the run's own device would differ between
/// backends. Build the network here, then hand it to [`to_run_device`].
pub fn init_device(device: &Device, seed: u64) -> Device {
    let host = if device.is_autodiff() {
        Device::flex().autodiff()
    } else {
        Device::flex()
    };
    host.seed(seed);
    host
}

/// `module`, built on an [`init_device`], with its weights drawn now, in the order the module
/// visits its parameters, and moved to `device`. burn initializes parameters lazily, on first
/// use and on the device they are on by then: without this, a GPU run would draw its weights
/// from the GPU's generator, in the order its first forward pass happened to touch them.
pub fn to_run_device<M: Module>(module: M, device: &Device) -> M {
    struct Draw;
    impl ModuleVisitor for Draw {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            // The first access runs the parameter's initializer (shared by all its clones).
            let _ = param.val();
        }
    }
    module.visit(&mut Draw);
    // `fork` keeps each parameter a leaf that requires its gradient (`to_device` would make a
    // drawn parameter an output of the move).
    module.fork(device)
}
