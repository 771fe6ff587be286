//! One simulated episode: the kinematic world state, its step dynamics (gripper motion, grasp,
//! compliant hose, self-centring insertion or jam), its phase, and what its cameras see.
//!
//! Dynamics per control step, in order: the action is clipped ([`MAX_STEP_XYZ`],
//! [`MAX_STEP_YAW`]); while the held object is engaged in the opening its lateral and yaw deltas
//! are absorbed by the compliant insertion; the gripper moves (its lowest point, or the held
//! object's tip, stays above the table); the grip command is binary (below [`GRIP_THRESHOLD`]
//! closes, at or above it opens) and the fingers move towards fully closed or fully open by at
//! most [`GRIP_SPEED`] per step; on any step on which the fingers close while still wider than
//! the object, the object is grasped if its grasp point is within the task's grasp tolerance
//! (default [`GRASP_TOLERANCE`]; the fingers centre it along their axis, the rest of the offset
//! stays) and, for a flat-sided part, its yaw within the task's yaw tolerance (default
//! [`GRASP_YAW_TOLERANCE`]) of the jaws' (the jaws square it up, so it is held at the gripper's
//! yaw modulo half a turn), and fingers that close past
//! the object's width on nothing stay closed until they are opened; an open command while
//! holding drops the object (a failure unless it is engaged in the target); the hose tip lags the
//! motion; and when the tip reaches the target's top inside its footprint, the insertion engages
//! if the tip is within the capture range (it self-centres) and is blocked otherwise: the part
//! rests on the target's top, and it may slide into the capture range and engage from there.
//! Every new blocked touch (the tip had been lifted off the top since the last one) counts; the
//! episode fails as a jam at `sim.jam_touches` touches. The episode succeeds once the tip is
//! `insert_depth` below the entry, and times out at `sim.max_steps`.

use actgaze_core::config::SimConfig;
use actgaze_core::{Condition, PixelBox, TaskName};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::camera::{Camera, cameras};
use crate::conditions::ConditionVisuals;
use crate::objects::{ObjectBoxes, object_boxes};
use crate::observation::{ACTION_DIM, MAX_STEP_XYZ, MAX_STEP_YAW, Phase, STATE_DIM, VIEWS};
use crate::render::{RenderedViews, RoleBoxes, render_views};
use crate::tasks::{Layout, hose::hose_primitives, instruction};
use crate::world::{Gripper, MAX_GAP, Scene, Vec3, pose, role, rot_z, wrap_angle};

/// Largest change of the opening per step (fraction of the full opening).
pub const GRIP_SPEED: f32 = 0.35;
/// Grip commands below this close the fingers; commands at or above it open them.
pub const GRIP_THRESHOLD: f32 = 0.5;
/// How far the tip must rise above the target's top to end a blocked touch, metres.
pub const TOUCH_RELEASE: f32 = 0.001;
/// Largest TCP offset from the grasp point (x, y in the gripper frame; z) at which closing the
/// fingers grasps the object, metres: the default of every task's
/// [`Layout::grasp_tolerance`](crate::tasks::Layout::grasp_tolerance), which
/// `sim.difficulty.tasks.<task>.grasp_mm` overrides.
pub const GRASP_TOLERANCE: [f32; 3] = [0.006, 0.006, 0.008];
/// Largest yaw offset at which closing grasps a flat-sided (keyed) part, radians (23 degrees):
/// parallel jaws that close on a part turned by less than this square it up against their
/// faces, so the part is then held at the gripper's yaw (modulo half a turn).
pub const GRASP_YAW_TOLERANCE: f32 = 0.40;
/// Where every episode's gripper starts, open.
pub const HOME: [f32; 4] = [0.0, -0.08, 0.16, 0.0];

/// Why an episode failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailureReason {
    /// The tip met the target outside the capture range `sim.jam_touches` times.
    Jam,
    /// The step limit was reached.
    Timeout,
    /// The gripper opened while holding the object before it was inserted.
    Dropped,
}

impl FailureReason {
    /// The lowercase name.
    pub fn as_str(self) -> &'static str {
        match self {
            FailureReason::Jam => "jam",
            FailureReason::Timeout => "timeout",
            FailureReason::Dropped => "dropped",
        }
    }
}

/// How an episode ended, in finer terms than [`Status`]: what a failure table counts.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// Inserted or assembled.
    Success,
    /// Timed out without ever coming near the grasp point (phase `grasp`) or closing the
    /// fingers.
    NeverReachedGrasp,
    /// Timed out without holding the object, after closing the fingers off the grasp point or
    /// hovering in the grasp zone.
    MissedGrasp,
    /// Opened the fingers while holding the object before it was engaged.
    Dropped,
    /// `sim.jam_touches` blocked touches of the target outside the capture range.
    Jam,
    /// Timed out holding the object without ever touching the target or aligning over it.
    TimeoutHolding,
    /// Timed out while aligning: the tip reached the alignment zone or touched the target, but
    /// never engaged deep enough.
    TimeoutAligning,
}

impl Outcome {
    /// Every outcome, success first, in the order a failure table prints them.
    pub const ALL: [Outcome; 7] = [
        Outcome::Success,
        Outcome::NeverReachedGrasp,
        Outcome::MissedGrasp,
        Outcome::Dropped,
        Outcome::Jam,
        Outcome::TimeoutHolding,
        Outcome::TimeoutAligning,
    ];

    /// The snake-case name used in records and reports.
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::NeverReachedGrasp => "never_reached_grasp",
            Outcome::MissedGrasp => "missed_grasp",
            Outcome::Dropped => "dropped",
            Outcome::Jam => "jam",
            Outcome::TimeoutHolding => "timeout_holding",
            Outcome::TimeoutAligning => "timeout_aligning",
        }
    }

    /// A short description for report tables.
    pub fn describe(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::NeverReachedGrasp => "never reached the grasp zone",
            Outcome::MissedGrasp => "missed the grasp",
            Outcome::Dropped => "dropped the object",
            Outcome::Jam => "jammed (blocked touches)",
            Outcome::TimeoutHolding => "timed out while holding",
            Outcome::TimeoutAligning => "timed out while aligning",
        }
    }
}

impl std::fmt::Display for Outcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The tip's error against the entry at one touch of the target.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ContactError {
    /// Lateral distance of the tip from the entry's axis, millimetres.
    pub lateral_mm: f32,
    /// Absolute yaw error against the nearest fitting yaw, degrees (0 for round parts).
    pub yaw_deg: f32,
}

/// What an episode did, beyond its status: the explanation of an outcome.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeDiagnostics {
    /// How it ended (`Running` episodes count as their current state would at a timeout).
    pub outcome: Outcome,
    /// The furthest phase reached (by the phase order approach < grasp < ... < insert).
    pub furthest_phase: Phase,
    /// The touch of the target with the smallest lateral error (engaging counts as a touch);
    /// `None` when the tip never met the target's top.
    pub closest_contact: Option<ContactError>,
    /// Blocked touches of the target.
    pub touches: usize,
    /// Closings of the fingers that grasped nothing.
    pub missed_closes: usize,
    /// Steps taken.
    pub steps: usize,
}

/// Where an episode stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    /// Still running.
    Running,
    /// The insertion or assembly is complete.
    Success,
    /// Failed, with the reason.
    Failed(FailureReason),
}

/// The held object's pose relative to the TCP.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Held {
    rel: Vec3,
    rel_yaw: f32,
}

/// Every object of an episode's scene at one point each ([`Episode::object_centres`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectCentres {
    /// The manipulated object named in the instruction: the mean of its parts' centres.
    pub object: Vec3,
    /// The target object named in the instruction (the cup, the plate, the mating brick, the
    /// board with its socket): the mean of its parts' centres.
    pub fixture: Vec3,
    /// Every other object: the scenery's holders and stands, then the distractors (where they
    /// stand on the table).
    pub others: Vec<Vec3>,
}

/// One seeded episode of one task under one visual condition.
#[derive(Debug, Clone)]
pub struct Episode {
    task: TaskName,
    seed: u64,
    side: usize,
    supersample: usize,
    max_steps: usize,
    layout: Layout,
    visuals: ConditionVisuals,
    gripper: Gripper,
    object_pos: Vec3,
    object_yaw: f32,
    held: Option<Held>,
    lag: Vec3,
    engaged: bool,
    steps: usize,
    status: Status,
    jam_touches: usize,
    touches: usize,
    resting: bool,
    missed_closes: usize,
    ever_held: bool,
    furthest: Phase,
    closest_contact: Option<ContactError>,
}

/// Salt of the layout stream, mixed with the task so that tasks differ for equal seeds.
const LAYOUT_SALT: u64 = 0x001A_7007_5EED;

/// What the cameras see at one step.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// RGB bytes `[views = 3, 3, side, side]`.
    pub rgb: Vec<u8>,
    /// The relevance boxes of the current phase per view.
    pub gt_boxes: [Vec<PixelBox>; VIEWS],
    /// Every role's visible box per view.
    pub roles: [RoleBoxes; VIEWS],
    /// The visible boxes of the two objects the instruction names, per view (what an external
    /// detector would box; not the phase's relevance regions).
    pub object_boxes: ObjectBoxes,
    /// The phase.
    pub phase: Phase,
    /// The robot state.
    pub state: [f32; STATE_DIM],
}

impl Episode {
    /// The episode `seed` of `task` under `condition`. `cfg` must be validated.
    pub fn new(task: TaskName, condition: Condition, seed: u64, cfg: &SimConfig) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ LAYOUT_SALT ^ ((task as u64) << 60));
        let mut layout = Layout::sample(task, &mut rng);
        layout.apply_difficulty(cfg.difficulty, cfg.image_side);
        let visuals = ConditionVisuals::new(condition, seed, &layout, &cfg.conditions, &cfg.scene);
        Episode {
            task,
            seed,
            side: cfg.image_side,
            supersample: cfg.supersample,
            max_steps: cfg.max_steps,
            object_pos: layout.object_start,
            object_yaw: layout.object_yaw,
            layout,
            visuals,
            gripper: Gripper {
                pos: Vec3::new(HOME[0], HOME[1], HOME[2]),
                yaw: HOME[3],
                opening: 1.0,
            },
            held: None,
            lag: Vec3::zeros(),
            engaged: false,
            steps: 0,
            status: Status::Running,
            jam_touches: cfg.jam_touches,
            touches: 0,
            resting: false,
            missed_closes: 0,
            ever_held: false,
            furthest: Phase::Approach,
            closest_contact: None,
        }
    }

    /// Blocked touches of the target so far.
    pub fn touches(&self) -> usize {
        self.touches
    }

    /// Whether the held part rests blocked on the target's top.
    pub fn resting(&self) -> bool {
        self.resting
    }

    /// The explanation of how the episode went so far (its outcome if it ended now by timeout).
    pub fn diagnostics(&self) -> EpisodeDiagnostics {
        let outcome = match self.status {
            Status::Success => Outcome::Success,
            Status::Failed(FailureReason::Jam) => Outcome::Jam,
            Status::Failed(FailureReason::Dropped) => Outcome::Dropped,
            Status::Failed(FailureReason::Timeout) | Status::Running => {
                if self.ever_held {
                    if self.touches > 0
                        || self.closest_contact.is_some()
                        || self.furthest >= Phase::Align
                    {
                        Outcome::TimeoutAligning
                    } else {
                        Outcome::TimeoutHolding
                    }
                } else if self.missed_closes > 0 || self.furthest >= Phase::Grasp {
                    Outcome::MissedGrasp
                } else {
                    Outcome::NeverReachedGrasp
                }
            }
        };
        EpisodeDiagnostics {
            outcome,
            furthest_phase: self.furthest,
            closest_contact: self.closest_contact,
            touches: self.touches,
            missed_closes: self.missed_closes,
            steps: self.steps,
        }
    }

    /// The task.
    pub fn task(&self) -> TaskName {
        self.task
    }

    /// The episode seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The task instance.
    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// The gripper.
    pub fn gripper(&self) -> &Gripper {
        &self.gripper
    }

    /// Steps taken.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Where the episode stands.
    pub fn status(&self) -> Status {
        self.status
    }

    /// Whether the episode has ended.
    pub fn done(&self) -> bool {
        self.status != Status::Running
    }

    /// Whether the object is held.
    pub fn holding(&self) -> bool {
        self.held.is_some()
    }

    /// Whether the held object is engaged in the opening (within the capture range).
    pub fn engaged(&self) -> bool {
        self.engaged
    }

    /// The object's yaw in the world.
    pub fn object_yaw(&self) -> f32 {
        self.object_yaw
    }

    /// The robot state `[x, y, z, yaw, opening]`.
    pub fn state(&self) -> [f32; STATE_DIM] {
        let g = &self.gripper;
        [g.pos.x, g.pos.y, g.pos.z, g.yaw, g.opening]
    }

    /// The object's grasp point in the world (where the TCP must be to grasp it).
    pub fn grasp_point(&self) -> Vec3 {
        self.object_pos + rot_z(self.layout.grasp_offset, self.object_yaw)
    }

    /// The hose's current bend (zero for rigid objects): the tip's offset from its rigid line.
    fn bend(&self) -> Vec3 {
        match (&self.layout.compliance, &self.held) {
            (Some(c), Some(_)) if !self.engaged => {
                let out_of_holder = ((self.object_pos.z - 0.002) / c.holder_top).clamp(0.0, 1.0);
                rot_z(c.rest_offset, self.gripper.yaw) * out_of_holder + self.lag
            }
            _ => Vec3::zeros(),
        }
    }

    /// The hose tip's current lag behind the gripper's motion (zero for rigid objects).
    pub fn lag(&self) -> Vec3 {
        if self.engaged {
            Vec3::zeros()
        } else {
            self.lag
        }
    }

    /// The object's tip (its insertion point) in the world.
    pub fn tip(&self) -> Vec3 {
        self.object_pos + self.bend()
    }

    /// The lateral error of the tip from the entry, in the target frame (x, y), metres.
    pub fn tip_error(&self) -> [f32; 2] {
        let d = rot_z(self.tip() - self.layout.entry, -self.layout.target_yaw);
        [d.x, d.y]
    }

    /// The yaw error of the object against the target (0 for round objects).
    pub fn yaw_error(&self) -> f32 {
        self.layout
            .symmetry
            .error(self.object_yaw, self.layout.target_yaw)
    }

    /// The phase, from the state: what the expert would be doing now.
    pub fn phase(&self) -> Phase {
        if self.engaged {
            return Phase::Insert;
        }
        let g = &self.gripper;
        if self.held.is_none() {
            let d = self.grasp_point() - g.pos;
            return if d.xy().norm() < 0.008 && d.z.abs() < 0.015 {
                Phase::Grasp
            } else {
                Phase::Approach
            };
        }
        let tip = self.tip();
        let to_entry = (tip - self.layout.entry).xy().norm();
        if to_entry < 0.008 && tip.z < self.layout.entry.z + 0.035 {
            Phase::Align
        } else if (self.object_pos - self.layout.object_start).xy().norm() < 0.01 {
            Phase::Lift
        } else {
            Phase::Transport
        }
    }

    /// Applies one action `[dx, dy, dz, dyaw, grip]`; does nothing once the episode is done.
    /// Non-finite entries count as zero.
    pub fn step(&mut self, action: &[f32; ACTION_DIM]) {
        if self.done() {
            return;
        }
        let a: [f32; ACTION_DIM] = std::array::from_fn(|i| {
            if action[i].is_finite() {
                action[i]
            } else {
                0.0
            }
        });
        let mut d = Vec3::new(a[0], a[1], a[2]).map(|v| v.clamp(-MAX_STEP_XYZ, MAX_STEP_XYZ));
        let mut dyaw = a[3].clamp(-MAX_STEP_YAW, MAX_STEP_YAW);
        let close = a[4] < GRIP_THRESHOLD;
        if self.engaged {
            // The compliant insertion absorbs lateral and rotational motion.
            d.x = 0.0;
            d.y = 0.0;
            dyaw = 0.0;
        }
        let before = self.gripper.pos;
        let g = &mut self.gripper;
        g.pos += d;
        g.pos.x = g.pos.x.clamp(-0.3, 0.3);
        g.pos.y = g.pos.y.clamp(-0.25, 0.3);
        g.pos.z = g.pos.z.min(0.3);
        g.yaw = wrap_angle(g.yaw + dyaw);
        // Keep the fingertips, or the held object's tip, above the table.
        let lowest = match &self.held {
            Some(h) => h.rel.z.min(0.0),
            None => 0.0,
        };
        g.pos.z = g.pos.z.max(0.001 - lowest);
        self.move_fingers(close);
        if self.done() {
            return;
        }
        self.follow();
        if let Some(c) = &self.layout.compliance {
            let v = self.gripper.pos - before;
            let lag = self.lag * c.lag_decay - Vec3::new(v.x, v.y, 0.0) * c.lag_gain;
            self.lag = if lag.norm() > c.max_lag {
                lag * (c.max_lag / lag.norm())
            } else {
                lag
            };
        }
        self.contact();
        self.furthest = self.furthest.max(self.phase());
        self.steps += 1;
        if self.status == Status::Running && self.steps >= self.max_steps {
            self.status = Status::Failed(FailureReason::Timeout);
        }
    }

    fn move_fingers(&mut self, close: bool) {
        let width = self.layout.grasp_width / MAX_GAP;
        let opening = self.gripper.opening;
        let goal: f32 = if close { 0.0 } else { 1.0 };
        let target = goal.clamp(opening - GRIP_SPEED, opening + GRIP_SPEED);
        if self.held.is_some() {
            if !close {
                self.gripper.opening = target;
                self.held = None;
                self.resting = false;
                if !self.engaged {
                    self.status = Status::Failed(FailureReason::Dropped);
                }
            }
            return;
        }
        self.gripper.opening = target;
        if close && opening > width {
            // The fingers close while still wider than the object: is its grasp region
            // between them?
            let g = self.gripper;
            let d = rot_z(self.grasp_point() - g.pos, -g.yaw);
            // The parallel jaws meet a flat-sided part the same way turned by half a turn.
            let keyed = self.layout.symmetry != crate::tasks::YawSymmetry::Any;
            let yaw_off = if keyed {
                crate::tasks::YawSymmetry::Half.error(g.yaw, self.object_yaw)
            } else {
                0.0
            };
            let [tx, ty, tz] = self.layout.grasp_tolerance;
            if d.x.abs() <= tx
                && d.y.abs() <= ty
                && d.z.abs() <= tz
                && yaw_off.abs() < self.layout.grasp_yaw_tolerance
            {
                self.gripper.opening = width;
                // The closing jaws square a flat-sided part up against their faces, and they
                // centre it along their axis (gripper y).
                self.object_yaw = wrap_angle(self.object_yaw - yaw_off);
                let rel_yaw = wrap_angle(self.object_yaw - g.yaw);
                let rel = Vec3::new(d.x, 0.0, d.z) - rot_z(self.layout.grasp_offset, rel_yaw);
                self.held = Some(Held { rel, rel_yaw });
                self.ever_held = true;
            } else if target <= width {
                // Closed past the object's width on nothing.
                self.missed_closes += 1;
            }
        }
    }

    /// Moves the held object with the gripper.
    fn follow(&mut self) {
        if let Some(h) = self.held {
            let g = &self.gripper;
            self.object_pos = g.pos + rot_z(h.rel, g.yaw);
            self.object_yaw = wrap_angle(g.yaw + h.rel_yaw);
        }
    }

    fn contact(&mut self) {
        if self.held.is_none() {
            return;
        }
        let l = &self.layout;
        let (entry, footprint, insert_depth) = (l.entry, l.footprint, l.insert_depth);
        let (capture_xy, capture_yaw) = (l.capture_xy, l.capture_yaw);
        let tip = self.tip();
        let [ex, ey] = self.tip_error();
        if self.engaged {
            let depth = entry.z - tip.z;
            if depth >= insert_depth - 1e-5 {
                self.status = Status::Success;
            } else if depth < -0.002 {
                self.engaged = false;
            }
            return;
        }
        let inside = ex.abs() <= footprint[0] && ey.abs() <= footprint[1];
        if !inside || tip.z > entry.z + TOUCH_RELEASE {
            self.resting = false;
        }
        if !inside || tip.z > entry.z {
            return;
        }
        let lateral = (ex * ex + ey * ey).sqrt();
        let yaw = self.yaw_error().abs();
        let touch = ContactError {
            lateral_mm: lateral * 1000.0,
            yaw_deg: yaw.to_degrees(),
        };
        if self
            .closest_contact
            .is_none_or(|c| touch.lateral_mm < c.lateral_mm)
        {
            self.closest_contact = Some(touch);
        }
        if lateral <= capture_xy && yaw <= capture_yaw {
            self.resting = false;
            // Self-centring: the tip slides onto the axis and the part turns into the key; the
            // gripper's compliance takes up the difference.
            self.lag = Vec3::zeros();
            let shift = Vec3::new(entry.x - tip.x, entry.y - tip.y, 0.0);
            let turn = self.yaw_error();
            if let Some(h) = &mut self.held {
                h.rel += rot_z(shift, -self.gripper.yaw);
                h.rel_yaw = wrap_angle(h.rel_yaw + turn);
            }
            self.engaged = true;
            self.follow();
            if entry.z - self.tip().z >= insert_depth - 1e-5 {
                self.status = Status::Success;
            }
        } else {
            // Blocked: the part rests on the target's top; a new touch counts.
            self.gripper.pos.z += entry.z - tip.z;
            self.follow();
            if !self.resting {
                self.resting = true;
                self.touches += 1;
                if self.touches >= self.jam_touches {
                    self.status = Status::Failed(FailureReason::Jam);
                }
            }
        }
    }

    /// The scene as rendered now: scenery, object, gripper, condition visuals.
    pub fn scene(&self) -> Scene {
        let mut primitives = self.layout.statics.clone();
        match &self.layout.compliance {
            Some(c) => hose_primitives(c, self.object_pos, self.tip(), &mut primitives),
            None => {
                let p = pose(self.object_pos, self.object_yaw);
                primitives.extend(self.layout.object.iter().map(|o| o.transformed(&p)));
            }
        }
        let mut g = self.gripper;
        if self.held.is_some() {
            g.opening = self.layout.grasp_width / MAX_GAP;
        }
        g.primitives(&mut primitives);
        primitives.extend_from_slice(&self.visuals.distractors);
        Scene {
            primitives,
            light: self.visuals.light,
            background: [0.30, 0.32, 0.36],
            glare: self.visuals.glare_at(self.steps),
            texture: self.visuals.texture,
        }
    }

    /// Where every object of the scene stands now, each at one point: what a generic detector
    /// would locate, never a part of an object (see [`ObjectCentres`]).
    pub fn object_centres(&self) -> ObjectCentres {
        let scene = self.scene();
        let mean_of = |bit: u8| -> Option<Vec3> {
            let parts: Vec<Vec3> = scene
                .primitives
                .iter()
                .filter(|p| p.role & bit != 0)
                .map(|p| p.pose.translation.vector)
                .collect();
            (!parts.is_empty()).then(|| parts.iter().sum::<Vec3>() / parts.len() as f32)
        };
        let object = mean_of(role::OBJECT).unwrap_or(self.object_pos);
        let fixture = mean_of(role::FIXTURE).unwrap_or(self.layout.target_centre);
        // The other scenery (holders, stands, the hose's plate), parts within 4 cm of a cluster's
        // first part taken as one object.
        let mut clusters: Vec<(Vec3, Vec3, usize)> = Vec::new();
        let skip =
            role::OBJECT | role::FIXTURE | role::TABLE | role::GRASP | role::TIP | role::TARGET;
        for p in self.layout.statics.iter().filter(|p| p.role & skip == 0) {
            let c = p.pose.translation.vector;
            match clusters
                .iter_mut()
                .find(|(first, _, _)| (first - c).norm() < 0.04)
            {
                Some((_, sum, n)) => {
                    *sum += c;
                    *n += 1;
                }
                None => clusters.push((c, c, 1)),
            }
        }
        let mut others: Vec<Vec3> = clusters.iter().map(|(_, s, n)| s / *n as f32).collect();
        others.extend(self.visuals.distractor_centres.iter().copied());
        ObjectCentres {
            object,
            fixture,
            others,
        }
    }

    /// The three cameras now.
    pub fn cameras(&self) -> [Camera; 3] {
        cameras(&self.gripper)
    }

    /// Renders the three views.
    pub fn render(&self) -> RenderedViews {
        render_views(&self.scene(), &self.cameras(), self.side, self.supersample)
    }

    /// Renders the three views and reads off the phase's ground-truth boxes.
    pub fn frame(&self) -> Frame {
        let views = self.render();
        let phase = self.phase();
        let gt_boxes = std::array::from_fn(|v| relevant_boxes(&views.roles[v], phase));
        Frame {
            rgb: views.rgb,
            gt_boxes,
            object_boxes: object_boxes(&views.roles),
            roles: views.roles,
            phase,
            state: self.state(),
        }
    }

    /// The instruction.
    pub fn instruction(&self) -> &'static str {
        instruction(self.task)
    }
}

/// The ground-truth relevance boxes of `phase` in one view: the grasp region while acquiring,
/// the target while transporting, and the target plus the tip while aligning and inserting.
pub fn relevant_boxes(roles: &RoleBoxes, phase: Phase) -> Vec<PixelBox> {
    let wanted = match phase {
        Phase::Approach | Phase::Grasp | Phase::Lift => [roles.grasp, None],
        Phase::Transport => [roles.target, None],
        Phase::Align | Phase::Insert => [roles.target, roles.tip],
    };
    wanted.into_iter().flatten().collect()
}
