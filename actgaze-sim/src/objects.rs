//! Object-level boxes: the visible boxes of the two objects every instruction names, the
//! manipulated object and the target object, as an external open-vocabulary detector
//! (Grounding-DINO-like) would give them. They are what the grounding baselines (CoT grounding,
//! ReconVLA-style implicit grounding) train on, and differ from the phase-specific relevance
//! regions of `gt_boxes` (grasp region, tip, target opening) that `S_GT` scores against: an
//! object box covers the whole object in every phase.
//!
//! The boxes are read from the renderer's ID buffer through the role bits
//! [`role::OBJECT`](crate::world::role::OBJECT) and [`role::FIXTURE`](crate::world::role::FIXTURE)
//! ([`RoleBoxes::object`], [`RoleBoxes::fixture`]), so they are exact, occlusion included;
//! `actgaze_core::detector` turns them into a detector's noisy boxes.

use actgaze_core::{PixelBox, TaskName};

use crate::observation::VIEWS;
use crate::render::RoleBoxes;

/// Objects named in every instruction: the manipulated object, then the target object.
pub const OBJECTS: usize = 2;

/// The objects' names, in the order of [`ObjectBoxes`]' inner arrays.
pub const OBJECT_NAMES: [&str; OBJECTS] = ["object", "target"];

/// Per view, per object, its visible box (pixel coordinates of the view), None when not visible.
pub type ObjectBoxes = [[Option<PixelBox>; OBJECTS]; VIEWS];

/// The object boxes of one frame from its per-view role boxes: `[view][0]` is the manipulated
/// object ([`RoleBoxes::object`]), `[view][1]` the target object ([`RoleBoxes::fixture`]).
pub fn object_boxes(roles: &[RoleBoxes; VIEWS]) -> ObjectBoxes {
    std::array::from_fn(|v| [roles[v].object, roles[v].fixture])
}

/// The phrases of `task`'s instruction that name its two objects, in [`OBJECT_NAMES`] order
/// (what a detector would be prompted with).
pub fn object_phrases(task: TaskName) -> [&'static str; OBJECTS] {
    match task {
        TaskName::Straw => ["straw", "cup lid"],
        TaskName::Hose => ["drain hose", "metal plate"],
        TaskName::Lego => ["yellow LEGO brick", "orange brick"],
        TaskName::Connector => ["24-pin connector", "motherboard socket"],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::instruction;

    #[test]
    fn object_boxes_take_the_object_then_the_fixture_of_each_view() {
        let b = |x: f32| PixelBox {
            x0: x,
            y0: 1.0,
            x1: x + 2.0,
            y1: 3.0,
        };
        let mut roles = [RoleBoxes::default(); VIEWS];
        roles[0].object = Some(b(1.0));
        roles[0].fixture = Some(b(5.0));
        roles[2].fixture = Some(b(9.0));
        roles[1].target = Some(b(7.0));
        let o = object_boxes(&roles);
        assert_eq!(o[0], [Some(b(1.0)), Some(b(5.0))]);
        assert_eq!(o[1], [None, None], "a relevance box is not an object box");
        assert_eq!(o[2], [None, Some(b(9.0))]);
    }

    #[test]
    fn every_phrase_occurs_in_its_instruction() {
        for task in TaskName::ALL {
            for p in object_phrases(task) {
                assert!(instruction(task).contains(p), "{task}: {p}");
            }
        }
    }
}
