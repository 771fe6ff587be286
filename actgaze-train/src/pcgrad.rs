//! PCGrad (Yu et al., 2020, "Gradient Surgery for Multi-Task Learning") over the action and
//! alignment gradients of Stage III, with dot products over the whole flattened parameter vector.
//!
//! For each task gradient `g_i` and the other task's gradient `g_j`: when `<g_i, g_j> < 0`, `g_i`
//! is projected onto the normal plane of `g_j`: `g_i' = g_i - <g_i, g_j> / ||g_j||^2 * g_j`. The
//! projected gradients are summed. With two tasks, each projects onto the other's *original*
//! gradient, so the random task order of the general algorithm makes no difference; the sum is
//! `(1 - d / ||g_1||^2) g_1 + (1 - d / ||g_2||^2) g_2` with `d = <g_1, g_2> < 0`, computed with one
//! pass over the parameters.

use burn::module::Module;
use burn::optim::GradientsParams;

use crate::grads::{combine, dot, squared_norm};

/// What PCGrad saw in one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PcGradStats {
    /// `<g_1, g_2>` before projection.
    pub dot: f64,
    /// `||g_1||`.
    pub norm_1: f64,
    /// `||g_2||`.
    pub norm_2: f64,
    /// Whether the gradients conflicted (`dot < 0`) and were projected.
    pub projected: bool,
}

impl PcGradStats {
    /// Cosine similarity of the two gradients.
    pub fn cosine(&self) -> f64 {
        self.dot / (self.norm_1 * self.norm_2).max(f64::MIN_POSITIVE)
    }
}

/// `g_i` projected onto the normal plane of `g_j` when they conflict, else `g_i` unchanged.
pub fn project_conflicting<M: Module>(
    module: &M,
    g_i: GradientsParams,
    g_j: &GradientsParams,
) -> GradientsParams {
    let d = dot(module, &g_i, g_j);
    let nj = squared_norm(module, g_j);
    if d >= 0.0 || nj == 0.0 {
        return g_i;
    }
    let copy = clone_grads(module, g_j);
    combine(module, g_i, 1.0, copy, (-d / nj) as f32)
}

/// A copy of `g` (gradients are consumed by the arithmetic).
pub fn clone_grads<M: Module>(module: &M, g: &GradientsParams) -> GradientsParams {
    struct Copy<'a> {
        src: &'a GradientsParams,
        out: GradientsParams,
    }
    impl burn::module::ModuleVisitor for Copy<'_> {
        fn visit_float<const D: usize>(
            &mut self,
            param: &burn::module::Param<burn::tensor::Tensor<D>>,
        ) {
            if let Some(t) = self.src.get::<D>(param.id) {
                self.out.register::<D>(param.id, t);
            }
        }
    }
    let mut v = Copy {
        src: g,
        out: GradientsParams::new(),
    };
    module.visit(&mut v);
    v.out
}

/// PCGrad of two task gradients: the sum of each projected onto the normal plane of the other
/// where they conflict; the plain sum where they do not.
pub fn pcgrad<M: Module>(
    module: &M,
    g_1: GradientsParams,
    g_2: GradientsParams,
) -> (GradientsParams, PcGradStats) {
    let d = dot(module, &g_1, &g_2);
    let (n1, n2) = (squared_norm(module, &g_1), squared_norm(module, &g_2));
    let stats = PcGradStats {
        dot: d,
        norm_1: n1.sqrt(),
        norm_2: n2.sqrt(),
        projected: false,
    };
    if d >= 0.0 || n1 == 0.0 || n2 == 0.0 {
        return (combine(module, g_1, 1.0, g_2, 1.0), stats);
    }
    let c1 = 1.0 - d / n1;
    let c2 = 1.0 - d / n2;
    (
        combine(module, g_1, c1 as f32, g_2, c2 as f32),
        PcGradStats {
            projected: true,
            ..stats
        },
    )
}
