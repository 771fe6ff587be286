//! The scripted expert: a privileged controller (it reads the true tip, grasp point, entry and
//! yaw errors) whose executed actions carry injected noise and deliberate mistakes, so that
//! demonstrations contain recoveries:
//! - in about half of the episodes, one lateral bump of 4-8 mm while aligning;
//! - in a share `sim.missed_grasp_demos` of them, a first grasp 1-2 cm off the grasp point: the
//!   fingers close on nothing, re-open, and the expert backs off and re-approaches;
//! - in a share `sim.off_centre_touch_demos`, a first descent 1.2-1.35 capture radii off the
//!   entry: the touch is blocked, and the expert lifts off and corrects.
//!
//! DART-style recording: a demonstration's action label is the expert's noise-free corrective
//! command for the state it is in; the executed action adds the noise. The noise is
//! `sim.expert_noise` metres (standard deviation per axis) scaled by phase: 1.0 while approaching
//! and transporting, 0.5 while lifting, 0.3 at the grasp, 0.15 while aligning (0.06 within 6 mm
//! of contact) and 0.1 while inserting; yaw noise is 5 rad per metre of that. The expert only descends onto the target once
//! the tip is within half the capture range (and half the yaw capture range), and backs off when a
//! disturbance pushes it out near contact.

use actgaze_core::config::SimConfig;
use actgaze_core::{Condition, TaskName};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::episode::Episode;
use crate::observation::{ACTION_DIM, MAX_STEP_XYZ, Phase};
use crate::tasks::YawSymmetry;
use crate::world::{MAX_GAP, Vec3};

/// Salt of the expert's noise stream.
const EXPERT_SALT: u64 = 0x0E8B_E270_015E;
/// Height of the pre-grasp pose above the grasp point, metres.
const PRE_GRASP: f32 = 0.035;
/// Height above the entry at which the tip hovers while aligning, metres.
const HOVER: f32 = 0.012;
/// Slope of the approach funnel: metres of height allowed above the grasp point per metre of
/// lateral distance beyond [`GRASP_FUNNEL_XY`].
const FUNNEL_SLOPE: f32 = 2.0;
/// Lateral distance within which the approach descends all the way to the grasp point, metres.
const GRASP_FUNNEL_XY: f32 = 0.002;
/// Height allowed above the grasp point per radian of yaw error beyond 0.05 rad, metres.
const FUNNEL_YAW: f32 = 0.1;
/// The expert closes the fingers within this lateral distance of the grasp point, metres
/// (the default grasp tolerance is 6 mm per axis), and within two thirds of a tighter tolerance.
const CLOSE_XY: f32 = 0.004;
/// ... and within this height of it, metres (the default tolerance is 8 mm), and within half of
/// a tighter one.
const CLOSE_Z: f32 = 0.004;
/// Slope of the funnel over the entry: metres of hover height per metre of lateral error
/// beyond 3 mm.
const ALIGN_FUNNEL_SLOPE: f32 = 1.5;
/// Descent per step while inserting, metres.
const INSERT_SPEED: f32 = 0.005;

/// One expert decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertAction {
    /// The noise-free corrective command: what a demonstration records.
    pub label: [f32; ACTION_DIM],
    /// The command actually executed: the label plus injected noise and disturbances.
    pub executed: [f32; ACTION_DIM],
}

/// The scripted expert of one episode, with its own seeded noise stream.
#[derive(Debug, Clone)]
pub struct Expert {
    rng: ChaCha8Rng,
    noise: f32,
    bump: Option<Vec3>,
    /// Offset of the deliberate first grasp from the grasp point (world xy), until it closed.
    miss: Option<Vec3>,
    /// Offset of the deliberate first descent, in capture radii along a direction (world xy),
    /// until the first blocked touch.
    touch: Option<Vec3>,
    /// The deliberate miss has commanded the fingers closed: hold still until they are.
    closing_miss: bool,
}

impl Expert {
    /// The expert for episode `seed` under `cfg` (its `expert_noise` and the shares of
    /// recovery demonstrations). `cfg` must be validated.
    pub fn new(seed: u64, cfg: &SimConfig) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ EXPERT_SALT);
        let offset = |rng: &mut ChaCha8Rng, p: f32, lo: f32, hi: f32| {
            rng.random_bool(f64::from(p.clamp(0.0, 1.0))).then(|| {
                let a = rng.random_range(0.0..std::f32::consts::TAU);
                let m = rng.random_range(lo..hi);
                Vec3::new(m * a.cos(), m * a.sin(), 0.0)
            })
        };
        let bump = offset(&mut rng, 0.5, 0.004, 0.008);
        let miss = offset(&mut rng, cfg.missed_grasp_demos, 0.010, 0.020);
        let touch = offset(&mut rng, cfg.off_centre_touch_demos, 1.2, 1.35);
        Expert {
            rng,
            noise: cfg.expert_noise,
            bump,
            miss,
            touch,
            closing_miss: false,
        }
    }

    /// The next action in `episode`.
    pub fn act(&mut self, episode: &Episode) -> ExpertAction {
        let label = expert_command(episode);
        let l = episode.layout();
        if episode.holding() || episode.gripper().opening < l.grasp_width / MAX_GAP - 0.02 {
            // Held, or the fingers closed on nothing: the deliberate miss is over.
            self.miss = None;
            self.closing_miss = false;
        }
        if episode.touches() > 0 || episode.engaged() {
            self.touch = None;
        }
        let mut executed = match (self.miss, self.touch) {
            (Some(_), _) if self.closing_miss => [0.0; ACTION_DIM],
            (Some(off), _) => {
                let c = command(episode, off, Vec3::zeros());
                self.closing_miss = c[4] < 0.5;
                c
            }
            (None, Some(off)) if episode.holding() => {
                command(episode, Vec3::zeros(), off * l.capture_xy)
            }
            _ => label,
        };
        let phase = episode.phase();
        let scale = match phase {
            Phase::Approach | Phase::Transport => 1.0,
            Phase::Grasp => 0.3,
            Phase::Lift => 0.5,
            Phase::Align if episode.tip().z < episode.layout().entry.z + 0.006 => 0.06,
            Phase::Align => 0.15,
            Phase::Insert => 0.1,
        };
        let sigma = self.noise * scale;
        for v in executed.iter_mut().take(3) {
            *v += sigma * self.rng.sample::<f32, _>(StandardNormal);
        }
        executed[3] += 5.0 * sigma * self.rng.sample::<f32, _>(StandardNormal);
        if phase == Phase::Align
            && !episode.engaged()
            && let Some(b) = self.bump.take()
        {
            executed[0] += b.x;
            executed[1] += b.y;
        }
        ExpertAction { label, executed }
    }
}

fn clip(v: f32, m: f32) -> f32 {
    v.clamp(-m, m)
}

/// The noise-free privileged expert command for the episode's current state.
pub fn expert_command(ep: &Episode) -> [f32; ACTION_DIM] {
    command(ep, Vec3::zeros(), Vec3::zeros())
}

/// The expert's command when it aims at the grasp point plus `grasp_off` and, holding the
/// object, at the entry plus `entry_off` (both world offsets; zero for the true command).
fn command(ep: &Episode, grasp_off: Vec3, entry_off: Vec3) -> [f32; ACTION_DIM] {
    let l = ep.layout();
    let g = ep.gripper();
    let m = MAX_STEP_XYZ;
    if !ep.holding() {
        let target = ep.grasp_point() + grasp_off;
        let dyaw = match l.symmetry {
            YawSymmetry::Any => 0.0,
            _ => YawSymmetry::Half.error(g.yaw, ep.object_yaw()),
        };
        let d = target - g.pos;
        if g.opening < l.grasp_width / MAX_GAP - 0.02 {
            // The fingers closed on nothing: open and back off upwards.
            return [0.0, 0.0, clip(target.z + PRE_GRASP - g.pos.z, m), 0.0, 1.0];
        }
        // A funnel: the height allowed above the grasp point grows with the lateral (and yaw)
        // distance, so the command is continuous in the state (no switch from descending to
        // rising 25 mm at a threshold, which a learned policy can only average into a stall).
        let xy = d.xy().norm();
        let allowed = (FUNNEL_SLOPE * (xy - GRASP_FUNNEL_XY).max(0.0)
            + FUNNEL_YAW * (dyaw.abs() - 0.05).max(0.0))
        .min(PRE_GRASP);
        let [tol_xy, _, tol_z] = l.grasp_tolerance;
        let close = xy < CLOSE_XY.min(tol_xy * 2.0 / 3.0)
            && d.z.abs() < CLOSE_Z.min(0.5 * tol_z)
            && dyaw.abs() < (0.5 * l.grasp_yaw_tolerance).min(0.1);
        return [
            clip(d.x, m),
            clip(d.y, m),
            clip(d.z + allowed, m),
            clip(dyaw, 0.2),
            if close { 0.0 } else { 1.0 },
        ];
    }
    if ep.engaged() {
        return [0.0, 0.0, -INSERT_SPEED, 0.0, 0.0];
    }
    let tip = ep.tip();
    let dyaw = clip(ep.yaw_error(), 0.2);
    let aim = l.entry + entry_off;
    let e = Vec3::new(aim.x - tip.x, aim.y - tip.y, 0.0);
    let lateral = e.norm();
    if tip.z < l.clear_z - 0.005 && lateral > 0.01 && !ep.resting() && tip.z < l.entry.z {
        // Lift straight up off the holder before moving sideways.
        return [0.0, 0.0, clip(l.clear_z - tip.z, m), 0.0, 0.0];
    }
    let yaw_ok =
        matches!(l.symmetry, YawSymmetry::Any) || ep.yaw_error().abs() < 0.5 * l.capture_yaw;
    // The hose's lag decays and grows with the correction itself: aim so that the tip lands.
    let (lag, settled) = match &l.compliance {
        Some(c) if lateral <= 0.003 => {
            let lag = ep.lag();
            (
                ((e + lag * (1.0 - c.lag_decay)) / (1.0 - c.lag_gain)) - e,
                lag.norm() < 0.15 * l.capture_xy,
            )
        }
        Some(_) => (Vec3::zeros(), false),
        None => (Vec3::zeros(), true),
    };
    let e = e + lag;
    // A funnel over the entry: the hover height grows continuously with the lateral error, from
    // HOVER within 3 mm to the transport height.
    let hover = l.entry.z
        + (HOVER + ALIGN_FUNNEL_SLOPE * (lateral - 0.003).max(0.0)).min(l.clear_z - l.entry.z);
    let ready = lateral < 0.5 * l.capture_xy && yaw_ok && settled;
    let dz = if tip.z > hover + 0.001 {
        clip(hover - tip.z, if ready { 0.015 } else { m })
    } else if ready {
        // Slow down to touch the entry just past contact, then push home.
        let to_contact = tip.z - l.entry.z;
        -(if to_contact > 0.0 {
            INSERT_SPEED.min(to_contact + 0.0005)
        } else {
            INSERT_SPEED
        })
    } else if tip.z < l.entry.z + 0.004 && lateral > 0.8 * l.capture_xy {
        // Back off a blocked touch.
        0.002
    } else if lateral > 0.003 {
        clip(hover - tip.z, m)
    } else {
        0.0
    };
    [clip(e.x, m), clip(e.y, m), dz, dyaw, 0.0]
}

/// The expert's plan for the next `h` steps from `ep`'s state: its noise-free commands along
/// the trajectory they produce (simulated on a copy of the episode; the copy's steps after it
/// ends repeat a hold command that keeps the grip). What a perfect chunking policy would output.
pub fn expert_chunk(ep: &Episode, h: usize) -> Vec<[f32; ACTION_DIM]> {
    let mut sim = ep.clone();
    let mut out = Vec::with_capacity(h);
    for _ in 0..h {
        let a = if sim.done() {
            let grip = out.last().map_or(1.0, |l: &[f32; ACTION_DIM]| l[4]);
            [0.0, 0.0, 0.0, 0.0, grip]
        } else {
            expert_command(&sim)
        };
        sim.step(&a);
        out.push(a);
    }
    out
}

/// `n` clean episodes (the tasks in turn, seeds `0..n`) advanced by 22 expert steps into their
/// aligning phase, so that every view shows the object and the target: the fixed scenes that
/// frame-throughput measurements render (`benches/sim.rs`, `cargo xtask bench`).
pub fn aligned_episodes(cfg: &SimConfig, n: usize) -> Vec<Episode> {
    (0..n as u64)
        .map(|seed| {
            let task = TaskName::ALL[seed as usize % TaskName::ALL.len()];
            let mut ep = Episode::new(task, Condition::Clean, seed, cfg);
            let mut ex = Expert::new(seed, cfg);
            for _ in 0..22 {
                let a = ex.act(&ep);
                ep.step(&a.executed);
            }
            ep
        })
        .collect()
}
