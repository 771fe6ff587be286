//! Canonical parameter ids. burn keys optimizer state by `ParamId`, which is random per process;
//! a model rebuilt from a checkpoint gets new ids, so a saved optimizer state would no longer
//! match its parameters. Every trainer model therefore gets ids numbered in traversal order
//! (`BASE + index`) right after it is built or loaded, in a fresh run and in a resumed one alike.

use burn::module::{Module, ModuleMapper, Param, ParamId};
use burn::tensor::Tensor;

/// First canonical id.
const BASE: u64 = 1 << 40;

struct Renumber {
    next: u64,
}

impl ModuleMapper for Renumber {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (_, value, mapper) = param.consume();
        let id = ParamId::from(BASE + self.next);
        self.next += 1;
        Param::from_mapped_value(id, value, mapper)
    }
}

/// `module` with its float parameters renumbered in traversal order.
pub fn canonical_param_ids<M: Module>(module: M) -> M {
    module.map(&mut Renumber { next: 0 })
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::module::ModuleVisitor;
    use burn::nn::LinearConfig;
    use burn::tensor::Device;

    struct Ids(Vec<ParamId>);
    impl ModuleVisitor for Ids {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.push(param.id);
        }
    }

    fn ids<M: Module>(m: &M) -> Vec<ParamId> {
        let mut v = Ids(Vec::new());
        m.visit(&mut v);
        v.0
    }

    #[test]
    fn two_builds_of_one_module_get_the_same_ids_and_keep_their_values() {
        let device = Device::flex();
        let a = LinearConfig::new(3, 2).init(&device);
        let b = LinearConfig::new(3, 2).init(&device);
        assert_ne!(ids(&a), ids(&b));
        let before = a.weight.val().try_into_vec_as::<f32>().expect("f32");
        let (a, b) = (canonical_param_ids(a), canonical_param_ids(b));
        assert_eq!(ids(&a), ids(&b));
        assert_eq!(
            a.weight.val().try_into_vec_as::<f32>().expect("f32"),
            before
        );
    }
}
