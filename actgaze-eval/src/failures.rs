//! How the closed-loop episodes failed: per method, the episodes per [`Outcome`] (a failure
//! table whose rows sum to the episodes), per furthest [`Phase`], and the closest lateral error
//! at contact of the episodes that touched the target, against the task's capture range.
//!
//! Everything here is computed from `report-records.json` (the [`EpisodeOutcome`]s) and the
//! seeds' layouts, so the numbers of `report.json`'s `failures` can be recomputed from them.
//!
//! ```
//! use actgaze_eval::failures::{MethodFailures, percentile};
//! assert_eq!(percentile(&[3.0, 1.0, 2.0], 0.5), Some(2.0));
//! let none = MethodFailures::of(&[]);
//! assert_eq!((none.episodes, none.outcomes.total()), (0, 0));
//! ```

use std::collections::BTreeMap;
use std::fmt::Write as _;

use actgaze_core::config::SimConfig;
use actgaze_core::{Condition, TaskName};
use actgaze_sim::tasks::YawSymmetry;
use actgaze_sim::{Episode, EpisodeOutcome, Outcome, Phase};
use serde::{Deserialize, Serialize};

use crate::markdown::Table;

/// Episodes per [`Outcome`], one field per outcome (named as [`Outcome::as_str`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct OutcomeCounts {
    /// [`Outcome::Success`].
    pub success: usize,
    /// [`Outcome::NeverReachedGrasp`].
    pub never_reached_grasp: usize,
    /// [`Outcome::MissedGrasp`].
    pub missed_grasp: usize,
    /// [`Outcome::Dropped`].
    pub dropped: usize,
    /// [`Outcome::Jam`].
    pub jam: usize,
    /// [`Outcome::TimeoutHolding`].
    pub timeout_holding: usize,
    /// [`Outcome::TimeoutAligning`].
    pub timeout_aligning: usize,
}

impl OutcomeCounts {
    fn slot(&mut self, outcome: Outcome) -> &mut usize {
        match outcome {
            Outcome::Success => &mut self.success,
            Outcome::NeverReachedGrasp => &mut self.never_reached_grasp,
            Outcome::MissedGrasp => &mut self.missed_grasp,
            Outcome::Dropped => &mut self.dropped,
            Outcome::Jam => &mut self.jam,
            Outcome::TimeoutHolding => &mut self.timeout_holding,
            Outcome::TimeoutAligning => &mut self.timeout_aligning,
        }
    }

    /// The episodes that ended as `outcome`.
    pub fn get(&self, outcome: Outcome) -> usize {
        match outcome {
            Outcome::Success => self.success,
            Outcome::NeverReachedGrasp => self.never_reached_grasp,
            Outcome::MissedGrasp => self.missed_grasp,
            Outcome::Dropped => self.dropped,
            Outcome::Jam => self.jam,
            Outcome::TimeoutHolding => self.timeout_holding,
            Outcome::TimeoutAligning => self.timeout_aligning,
        }
    }

    /// Counts one more episode that ended as `outcome`.
    pub fn add(&mut self, outcome: Outcome) {
        *self.slot(outcome) += 1;
    }

    /// All episodes counted.
    pub fn total(&self) -> usize {
        Outcome::ALL.iter().map(|&o| self.get(o)).sum()
    }
}

/// Episodes per furthest [`Phase`] reached, one field per phase (named as [`Phase::as_str`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PhaseCounts {
    /// [`Phase::Approach`].
    pub approach: usize,
    /// [`Phase::Grasp`].
    pub grasp: usize,
    /// [`Phase::Lift`].
    pub lift: usize,
    /// [`Phase::Transport`].
    pub transport: usize,
    /// [`Phase::Align`].
    pub align: usize,
    /// [`Phase::Insert`].
    pub insert: usize,
}

impl PhaseCounts {
    fn slot(&mut self, phase: Phase) -> &mut usize {
        match phase {
            Phase::Approach => &mut self.approach,
            Phase::Grasp => &mut self.grasp,
            Phase::Lift => &mut self.lift,
            Phase::Transport => &mut self.transport,
            Phase::Align => &mut self.align,
            Phase::Insert => &mut self.insert,
        }
    }

    /// The episodes whose furthest phase was `phase`.
    pub fn get(&self, phase: Phase) -> usize {
        match phase {
            Phase::Approach => self.approach,
            Phase::Grasp => self.grasp,
            Phase::Lift => self.lift,
            Phase::Transport => self.transport,
            Phase::Align => self.align,
            Phase::Insert => self.insert,
        }
    }

    /// Counts one more episode whose furthest phase was `phase`.
    pub fn add(&mut self, phase: Phase) {
        *self.slot(phase) += 1;
    }

    /// All episodes counted.
    pub fn total(&self) -> usize {
        Phase::ALL.iter().map(|&p| self.get(p)).sum()
    }
}

/// The closest contacts of one method's episodes that touched the target.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ContactSummary {
    /// Median closest lateral error, mm.
    pub median_mm: f64,
    /// 90th percentile of the closest lateral error, mm.
    pub p90_mm: f64,
    /// Median yaw error at those contacts, degrees (0 for round parts).
    pub median_yaw_deg: f64,
}

/// How one method's episodes ended.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MethodFailures {
    /// Episodes.
    pub episodes: usize,
    /// Episodes per outcome; they sum to `episodes`.
    pub outcomes: OutcomeCounts,
    /// Episodes per furthest phase; they sum to `episodes`.
    pub furthest_phase: PhaseCounts,
    /// Episodes whose tip met the target's top at least once.
    pub touched: usize,
    /// Their closest lateral errors; `None` when no episode touched.
    pub contact: Option<ContactSummary>,
}

impl MethodFailures {
    /// Counts `outcomes` (the episodes of one method).
    pub fn of(outcomes: &[EpisodeOutcome]) -> MethodFailures {
        let mut counts = OutcomeCounts::default();
        let mut phases = PhaseCounts::default();
        for o in outcomes {
            counts.add(o.diagnostics.outcome);
            phases.add(o.diagnostics.furthest_phase);
        }
        let lateral = lateral_errors_mm(outcomes);
        let yaw: Vec<f64> = outcomes
            .iter()
            .filter_map(|o| o.diagnostics.closest_contact)
            .map(|c| f64::from(c.yaw_deg))
            .filter(|v| v.is_finite())
            .collect();
        let contact = match (
            percentile(&lateral, 0.5),
            percentile(&lateral, 0.9),
            percentile(&yaw, 0.5),
        ) {
            (Some(median_mm), Some(p90_mm), median_yaw) => Some(ContactSummary {
                median_mm,
                p90_mm,
                median_yaw_deg: median_yaw.unwrap_or(0.0),
            }),
            _ => None,
        };
        MethodFailures {
            episodes: outcomes.len(),
            outcomes: counts,
            furthest_phase: phases,
            touched: lateral.len(),
            contact,
        }
    }
}

/// The closest lateral error at contact (mm) of each episode that touched the target, in
/// episode order (non-finite values left out).
pub fn lateral_errors_mm(outcomes: &[EpisodeOutcome]) -> Vec<f64> {
    outcomes
        .iter()
        .filter_map(|o| o.diagnostics.closest_contact)
        .map(|c| f64::from(c.lateral_mm))
        .filter(|v| v.is_finite())
        .collect()
}

/// The capture range of a set of episodes (it depends on each seed's layout).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CaptureRange {
    /// Median lateral capture radius over the episodes, mm.
    pub lateral_mm: f64,
    /// Smallest and largest lateral capture radius over the episodes, mm.
    pub lateral_mm_span: (f64, f64),
    /// Median yaw capture range, degrees; `None` for round parts (any yaw fits).
    pub yaw_deg: Option<f64>,
}

impl CaptureRange {
    /// The capture ranges of the episodes `seeds` of `task` under `condition`, from their
    /// layouts (`Episode::new(..).layout()`); `None` without seeds.
    pub fn of_episodes(
        task: TaskName,
        condition: Condition,
        seeds: &[u64],
        sim: &SimConfig,
    ) -> Option<CaptureRange> {
        let layouts: Vec<(f64, Option<f64>)> = seeds
            .iter()
            .map(|&seed| {
                let episode = Episode::new(task, condition, seed, sim);
                let l = episode.layout();
                let yaw =
                    (l.symmetry != YawSymmetry::Any).then(|| f64::from(l.capture_yaw).to_degrees());
                (1000.0 * f64::from(l.capture_xy), yaw)
            })
            .collect();
        let lateral: Vec<f64> = layouts.iter().map(|l| l.0).collect();
        let yaw: Vec<f64> = layouts.iter().filter_map(|l| l.1).collect();
        let lo = lateral.iter().copied().reduce(f64::min)?;
        let hi = lateral.iter().copied().reduce(f64::max)?;
        Some(CaptureRange {
            lateral_mm: percentile(&lateral, 0.5)?,
            lateral_mm_span: (lo, hi),
            yaw_deg: percentile(&yaw, 0.5),
        })
    }

    /// Whether the lateral range differs between episodes by more than 0.01 mm.
    pub fn varies(&self) -> bool {
        self.lateral_mm_span.1 - self.lateral_mm_span.0 > 0.01
    }
}

/// `report.json`'s `failures`: how each method's closed-loop episodes ended.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Failures {
    /// The episodes' capture range; `None` without episodes.
    pub capture: Option<CaptureRange>,
    /// Per method (`base`, `actgaze`, ...), as the success table names them.
    pub methods: BTreeMap<String, MethodFailures>,
}

impl Failures {
    /// Counts the episodes of every method.
    pub fn of(
        episodes: &BTreeMap<String, Vec<EpisodeOutcome>>,
        capture: Option<CaptureRange>,
    ) -> Failures {
        Failures {
            capture,
            methods: episodes
                .iter()
                .map(|(k, o)| (k.clone(), MethodFailures::of(o)))
                .collect(),
        }
    }

    /// The Markdown section: the failure table of `condition` (one row per method, one column
    /// per [`Outcome`] in [`Outcome::ALL`] order headed by [`Outcome::describe`], and the total)
    /// and one line per method with its closest contacts and furthest phases. Empty without
    /// methods.
    pub fn to_markdown(&self, condition: Condition) -> String {
        if self.methods.is_empty() {
            return String::new();
        }
        let mut s = format!("\nHow the episodes ended ({condition}), episodes per outcome:\n\n");
        let header = std::iter::once("method".to_string())
            .chain(Outcome::ALL.iter().map(|o| o.describe().to_string()))
            .chain(std::iter::once("total".to_string()));
        let mut table = Table::new(header);
        for (k, m) in &self.methods {
            let counts = Outcome::ALL.iter().map(|&o| m.outcomes.get(o).to_string());
            table.row(
                std::iter::once(k.clone())
                    .chain(counts)
                    .chain(std::iter::once(m.episodes.to_string())),
            );
        }
        s.push_str(&table.to_string());
        let capture = match &self.capture {
            Some(c) if c.varies() => format!(
                "capture range {:.2} mm, the median of {:.2}-{:.2} mm over the seeds",
                c.lateral_mm, c.lateral_mm_span.0, c.lateral_mm_span.1
            ),
            Some(c) => format!("capture range {:.2} mm", c.lateral_mm),
            None => "capture range unknown".into(),
        };
        let yaw_capture = self.capture.and_then(|c| c.yaw_deg);
        let _ = writeln!(
            s,
            "\nClosest lateral error at contact, episodes that touched the target ({capture}), \
             and the furthest phase reached:\n"
        );
        for (k, m) in &self.methods {
            let _ = write!(s, "- {k}: touched {}/{}", m.touched, m.episodes);
            match (&m.contact, yaw_capture) {
                (Some(c), Some(yaw)) => {
                    let _ = write!(
                        s,
                        ", median {:.2} mm, p90 {:.2} mm, median yaw {:.1}° (capture {yaw:.1}°)",
                        c.median_mm, c.p90_mm, c.median_yaw_deg
                    );
                }
                (Some(c), None) => {
                    let _ = write!(s, ", median {:.2} mm, p90 {:.2} mm", c.median_mm, c.p90_mm);
                }
                (None, _) => {}
            }
            s.push_str("; furthest phase ");
            let phases: Vec<String> = Phase::ALL
                .iter()
                .map(|&p| format!("{p} {}", m.furthest_phase.get(p)))
                .collect();
            s.push_str(&phases.join(", "));
            s.push('\n');
        }
        s
    }
}

/// The `q`-quantile (`q` in [0, 1]) of `values` by linear interpolation between the order
/// statistics (position `q * (n - 1)`); `None` when `values` is empty.
pub fn percentile(values: &[f64], q: f64) -> Option<f64> {
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let last = sorted.len().checked_sub(1)?;
    let pos = q.clamp(0.0, 1.0) * last as f64;
    let (i, frac) = (pos.floor() as usize, pos.fract());
    let lo = sorted[i];
    Some(match sorted.get(i + 1) {
        Some(&hi) if frac > 0.0 => lo + frac * (hi - lo),
        _ => lo,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use actgaze_sim::{ContactError, EpisodeDiagnostics};

    fn outcome(seed: u64, outcome: Outcome, phase: Phase, lateral: Option<f32>) -> EpisodeOutcome {
        EpisodeOutcome {
            seed,
            success: outcome == Outcome::Success,
            failure: None,
            steps: 10,
            diagnostics: EpisodeDiagnostics {
                outcome,
                furthest_phase: phase,
                closest_contact: lateral.map(|lateral_mm| ContactError {
                    lateral_mm,
                    yaw_deg: 2.0,
                }),
                touches: usize::from(lateral.is_some()),
                missed_closes: 0,
                steps: 10,
            },
        }
    }

    /// `k + 1` episodes of the `k`-th outcome: every column has a different, non-zero count.
    fn episodes() -> Vec<EpisodeOutcome> {
        let mut v = Vec::new();
        for (k, &o) in Outcome::ALL.iter().enumerate() {
            for i in 0..=k {
                let touched = matches!(o, Outcome::Success | Outcome::Jam);
                let lateral = touched.then_some(0.5 * (i + 1) as f32);
                v.push(outcome(v.len() as u64, o, Phase::ALL[k % 6], lateral));
            }
        }
        v
    }

    #[test]
    fn counts_per_outcome_and_phase_sum_to_the_episodes() {
        let m = MethodFailures::of(&episodes());
        assert_eq!(m.episodes, 28);
        for (k, &o) in Outcome::ALL.iter().enumerate() {
            assert_eq!(m.outcomes.get(o), k + 1, "{o}");
        }
        assert_eq!(m.outcomes.total(), 28);
        assert_eq!(m.furthest_phase.total(), 28);
        // Outcome k lands in phase k % 6: the first phase gets outcomes 0 and 6.
        assert_eq!(m.furthest_phase.get(Phase::Approach), 1 + 7);
        assert_eq!(m.furthest_phase.get(Phase::Insert), 6);
        // Success (1 episode: 0.5 mm) and jam (5 episodes: 0.5..=2.5 mm) touched.
        assert_eq!(m.touched, 6);
        let c = m.contact.expect("touched");
        // Sorted 0.5, 0.5, 1, 1.5, 2, 2.5: the median lies between 1 and 1.5, the 90th
        // percentile (position 4.5) between 2 and 2.5.
        assert!((c.median_mm - 1.25).abs() < 1e-9, "{c:?}");
        assert!((c.p90_mm - 2.25).abs() < 1e-9, "{c:?}");
        assert!((c.median_yaw_deg - 2.0).abs() < 1e-9);
    }

    #[test]
    fn the_counts_serialize_as_named_fields() {
        let mut c = OutcomeCounts::default();
        c.add(Outcome::TimeoutAligning);
        let json = serde_json::to_value(c).expect("serialize");
        for o in Outcome::ALL {
            assert!(json.get(o.as_str()).is_some(), "{o}");
        }
        assert_eq!(json["timeout_aligning"], 1);
        let back: OutcomeCounts = serde_json::from_value(json).expect("deserialize");
        assert_eq!(back, c);
    }

    #[test]
    fn percentiles_interpolate_between_order_statistics() {
        assert_eq!(percentile(&[], 0.5), None);
        assert_eq!(percentile(&[4.0], 0.9), Some(4.0));
        assert_eq!(percentile(&[1.0, 2.0, 3.0, 4.0], 0.5), Some(2.5));
        let ten: Vec<f64> = (1..=10).map(f64::from).collect();
        let p90 = percentile(&ten, 0.9).expect("values");
        assert!((p90 - 9.1).abs() < 1e-9, "{p90}");
        assert_eq!(percentile(&ten, 1.0), Some(10.0));
    }

    #[test]
    fn capture_ranges_come_from_the_layouts() {
        let sim = SimConfig::default();
        assert_eq!(
            CaptureRange::of_episodes(TaskName::Straw, Condition::Clean, &[], &sim),
            None
        );
        let seeds = [1_000_000, 1_000_001, 1_000_002];
        let straw = CaptureRange::of_episodes(TaskName::Straw, Condition::Clean, &seeds, &sim)
            .expect("seeds");
        let first = Episode::new(TaskName::Straw, Condition::Clean, seeds[0], &sim);
        let mm = 1000.0 * f64::from(first.layout().capture_xy);
        assert!(straw.lateral_mm_span.0 <= mm && mm <= straw.lateral_mm_span.1);
        assert!(
            straw.lateral_mm > 0.0 && straw.yaw_deg.is_none(),
            "{straw:?}"
        );
        let connector =
            CaptureRange::of_episodes(TaskName::Connector, Condition::Clean, &seeds, &sim)
                .expect("seeds");
        assert!(connector.yaw_deg.is_some_and(|y| y > 0.0), "{connector:?}");
    }
}
