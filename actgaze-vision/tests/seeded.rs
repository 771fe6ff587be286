//! Initial weights depend only on their seed: burn-flex's random generator is one per process,
//! and `init_seeded` keeps another thread's seeding and drawing (a second run in the process,
//! another test of the same binary) out of a network's draws.

use std::sync::atomic::{AtomicBool, Ordering};

use actgaze_vision::{Vit, VitConfig, init_seeded};
use burn::module::{Module, ModuleVisitor, Param};
use burn::tensor::{Device, Tensor};

struct Values(Vec<f32>);

impl ModuleVisitor for Values {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0
            .extend(param.val().into_data().try_into_vec::<f32>().expect("f32"));
    }
}

fn vit(device: &Device, seed: u64) -> Vit {
    init_seeded(device, seed, |d| {
        VitConfig::new(32, 2)
            .with_d_model(16)
            .with_layers(2)
            .with_heads(2)
            .init(d)
    })
    .expect("valid config")
}

fn weights(vit: &Vit) -> Vec<f32> {
    let mut values = Values(Vec::new());
    vit.visit(&mut values);
    values.0
}

#[test]
fn weights_drawn_from_a_seed_do_not_depend_on_what_other_threads_draw() {
    let device = Device::flex();
    let alone = weights(&vit(&device, 7));
    assert_ne!(
        alone,
        weights(&vit(&device, 8)),
        "another seed, other weights"
    );
    let stop = AtomicBool::new(false);
    std::thread::scope(|scope| {
        // Two other threads seed the generator and draw from it the whole time.
        for seed in [8, 9] {
            let (device, stop) = (&device, &stop);
            scope.spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    let _ = vit(device, seed);
                }
            });
        }
        let changed = (0..30)
            .filter(|_| weights(&vit(&device, 7)) != alone)
            .count();
        stop.store(true, Ordering::Relaxed);
        assert_eq!(
            changed, 0,
            "the weights of seed 7 changed in {changed} of 30 draws"
        );
    });
}
