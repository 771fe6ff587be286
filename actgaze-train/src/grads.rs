//! Whole-model gradient arithmetic over burn's `GradientsParams`: squared norms, dot products,
//! global-norm clipping and linear combinations, each over the flattened vector of all
//! parameters. A parameter a loss does not reach has no gradient entry and counts as zero.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;

fn add(acc: Option<Tensor<1>>, x: Tensor<1>) -> Option<Tensor<1>> {
    Some(match acc {
        Some(a) => a + x,
        None => x,
    })
}

fn scalar(t: Option<Tensor<1>>) -> f64 {
    t.map(|t| f64::from(crate::parallel::ScalarF32::into_scalar_f32(t)))
        .unwrap_or(0.0)
}

struct Dot<'a> {
    a: &'a GradientsParams,
    b: &'a GradientsParams,
    acc: Option<Tensor<1>>,
}

impl ModuleVisitor for Dot<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let (Some(x), Some(y)) = (self.a.get::<D>(param.id), self.b.get::<D>(param.id)) {
            self.acc = add(self.acc.take(), (x * y).sum());
        }
    }
}

/// `<a, b>` over all parameters of `module`.
pub fn dot<M: Module>(module: &M, a: &GradientsParams, b: &GradientsParams) -> f64 {
    let mut v = Dot { a, b, acc: None };
    module.visit(&mut v);
    scalar(v.acc)
}

/// `||g||^2` over all parameters of `module`.
pub fn squared_norm<M: Module>(module: &M, g: &GradientsParams) -> f64 {
    dot(module, g, g)
}

struct Combine<'a> {
    a: &'a mut GradientsParams,
    b: &'a mut GradientsParams,
    ca: f32,
    cb: f32,
    out: GradientsParams,
}

impl ModuleVisitor for Combine<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let x = self.a.remove::<D>(param.id).map(|x| x.mul_scalar(self.ca));
        let y = self.b.remove::<D>(param.id).map(|y| y.mul_scalar(self.cb));
        let sum = match (x, y) {
            (Some(x), Some(y)) => Some(x + y),
            (x, y) => x.or(y),
        };
        if let Some(s) = sum {
            self.out.register::<D>(param.id, s);
        }
    }
}

/// `ca * a + cb * b`, consuming both.
pub fn combine<M: Module>(
    module: &M,
    mut a: GradientsParams,
    ca: f32,
    mut b: GradientsParams,
    cb: f32,
) -> GradientsParams {
    let mut v = Combine {
        a: &mut a,
        b: &mut b,
        ca,
        cb,
        out: GradientsParams::new(),
    };
    module.visit(&mut v);
    v.out
}

/// `c * g`.
pub fn scale<M: Module>(module: &M, g: GradientsParams, c: f32) -> GradientsParams {
    combine(module, g, c, GradientsParams::new(), 0.0)
}

/// Clips `g` to global L2 norm `max_norm` (0 = off); returns the gradients and the norm before
/// clipping.
pub fn clip_global_norm<M: Module>(
    module: &M,
    g: GradientsParams,
    max_norm: f32,
) -> (GradientsParams, f64) {
    let norm = squared_norm(module, &g).sqrt();
    if max_norm > 0.0 && norm > max_norm as f64 {
        (scale(module, g, (max_norm as f64 / norm) as f32), norm)
    } else {
        (g, norm)
    }
}
