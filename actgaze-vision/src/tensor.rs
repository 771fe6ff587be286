//! Helpers every crate above this one uses: reading a tensor's values back, and drawing a
//! network's initial weights so that every backend starts from the same ones.

use std::sync::Mutex;

use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};

/// The values of an f32 tensor, in row-major order (a sync with the device).
///
/// # Panics
/// When the tensor does not hold f32 values (every float tensor of the workspace does).
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.try_into_vec_as::<f32>().expect("an f32 tensor")
}

/// burn-flex's random generator is one per process, not one per device handle: two threads
/// that seed it and draw from it at once (two runs in one process: a library caller's threads,
/// the tests of one test binary) would interleave their draws, and each would start from
/// weights that depend on the other's timing. Every seeding and drawing of initial weights
/// holds this lock ([`init_seeded`]).
static DRAWS: Mutex<()> = Mutex::new(());

/// A network for a run on `device` whose weights are drawn from `seed`, the same on every
/// backend: `build` makes it on burn-flex (with autodiff when `device` has it), whatever
/// `device` is, since each backend has its own generator; its weights are drawn there, in the
/// order the module visits its parameters ([`to_run_device`]), and it is moved to `device`.
/// The seeding, `build` and the drawing hold a process-wide lock, so the weights depend only on
/// `seed` and `build`, not on what other threads of the process draw at the same time.
///
/// # Errors
/// What `build` returns.
pub fn init_seeded<M: Module, E>(
    device: &Device,
    seed: u64,
    build: impl FnOnce(&Device) -> Result<M, E>,
) -> Result<M, E> {
    let _draws = DRAWS.lock().unwrap_or_else(|e| e.into_inner());
    let host = if device.is_autodiff() {
        Device::flex().autodiff()
    } else {
        Device::flex()
    };
    host.seed(seed);
    Ok(to_run_device(build(&host)?, device))
}

/// `module`, built on burn-flex ([`init_seeded`]), with its weights drawn now, in the order the module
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
