//! Stage I's convergence, read off its validation curve in `metrics.jsonl`: whether the
//! validation action loss reached `stage1.eps_act` (the stopping rule), its final value, and the
//! least-squares slope of the validation loss over the last fifth of the curve. The paper
//! requires a converged Stage I policy before Stage II; a run that stops at the step cap far
//! above `eps_act` with its loss still falling is flagged instead of going on silently.
//!
//! "Still clearly falling" is defined as: the fitted line, continued for another fifth of the
//! steps taken, would lower the validation loss by more than [`STILL_FALLING`] (2 %) of its
//! final value. The slope is a least-squares fit over the validation points of the last fifth of
//! the steps (at least the last two), per 1000 steps. 2 % is a chosen tolerance, not a measured
//! one; for scale, the quick preset's straw curve fell 6 % from step 1,500 to 2,000 (README).
//! The projection is a diagnostic, not a forecast: the learning rate decays along the cosine
//! schedule, so a longer run would also flatten later.
//!
//! ```
//! use actgaze_core::convergence::Convergence;
//!
//! // A curve cut off mid-descent, far above eps_act.
//! let curve: Vec<(usize, f64)> = (1..=20).map(|k| (50 * k, 1.0 / k as f64)).collect();
//! let c = Convergence::from_curve(&curve, 0.002, 1000).expect("a curve");
//! assert!(!c.reached_eps_act && c.not_converged);
//! assert!(c.slope_per_1000.expect("fitted") < 0.0);
//! assert!(c.line().contains("WARNING"));
//! ```

use serde::{Deserialize, Serialize};

use crate::run::{MetricLine, RunLayout};

/// The fraction of the curve (by steps) the slope is fitted on: the last fifth.
pub const TAIL_FRACTION: f64 = 0.2;

/// The projected relative drop over another fifth of the steps above which a curve is still
/// clearly falling (see the module docs).
pub const STILL_FALLING: f64 = 0.02;

/// The metric stage name of Stage I (`actgaze_core::Stage::Stage1.name()`).
const STAGE1: &str = crate::stage::STAGE1;

/// Stage I's convergence (`report.json`'s `stage1_convergence`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Convergence {
    /// The stopping threshold `stage1.eps_act`.
    pub eps_act: f32,
    /// Steps Stage I took (the last validation's step).
    pub steps: usize,
    /// Its step cap, `stage1.optim.steps`.
    pub step_cap: usize,
    /// Whether the final validation loss is below `eps_act` (the stopping rule's test).
    pub reached_eps_act: bool,
    /// The final validation action loss.
    pub final_val_loss: f64,
    /// Least-squares slope of the validation loss over the last fifth of the curve, per 1000
    /// steps (at least the last two validation points); absent without a curve of two points.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub slope_per_1000: Option<f64>,
    /// Validation points the slope was fitted on.
    #[serde(default)]
    pub fit_points: usize,
    /// The fitted line's drop over another fifth of the steps, as a fraction of the final loss
    /// (positive while the loss falls).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub projected_drop: Option<f64>,
    /// Not converged: `eps_act` not reached and the loss still clearly falling
    /// (`projected_drop > STILL_FALLING`).
    pub not_converged: bool,
}

impl Convergence {
    /// The convergence of a validation curve `(step, val_loss)` (any order; a step given twice
    /// keeps its last value). `None` for an empty curve.
    pub fn from_curve(curve: &[(usize, f64)], eps_act: f32, step_cap: usize) -> Option<Self> {
        let mut points: Vec<(usize, f64)> = Vec::with_capacity(curve.len());
        for &(step, v) in curve.iter().filter(|(_, v)| v.is_finite()) {
            match points.iter_mut().find(|(s, _)| *s == step) {
                Some(p) => p.1 = v,
                None => points.push((step, v)),
            }
        }
        points.sort_by_key(|&(s, _)| s);
        let &(steps, final_val_loss) = points.last()?;
        let from = (1.0 - TAIL_FRACTION) * steps as f64;
        let mut tail: Vec<(usize, f64)> = points
            .iter()
            .copied()
            .filter(|&(s, _)| s as f64 >= from)
            .collect();
        if tail.len() < 2 {
            tail = points[points.len().saturating_sub(2)..].to_vec();
        }
        let slope_per_1000 = (tail.len() >= 2).then(|| 1000.0 * least_squares_slope(&tail));
        let projected_drop = slope_per_1000
            .filter(|_| final_val_loss > 0.0)
            .map(|k| -k * TAIL_FRACTION * steps as f64 / 1000.0 / final_val_loss);
        let reached_eps_act = (final_val_loss as f32) < eps_act;
        Some(Convergence {
            eps_act,
            steps,
            step_cap,
            reached_eps_act,
            final_val_loss,
            slope_per_1000,
            fit_points: if slope_per_1000.is_some() {
                tail.len()
            } else {
                0
            },
            projected_drop,
            not_converged: !reached_eps_act && projected_drop.is_some_and(|d| d > STILL_FALLING),
        })
    }

    /// Stage I's convergence from the text of a `metrics.jsonl` (lines of other stages and lines
    /// that do not parse are skipped). `None` when it holds no Stage I validation.
    pub fn of_metrics(text: &str, eps_act: f32, step_cap: usize) -> Option<Self> {
        let curve: Vec<(usize, f64)> = text
            .lines()
            .filter_map(|l| MetricLine::parse(l).ok())
            .filter(|m| m.stage == STAGE1)
            .filter_map(|m| Some((m.step, m.val_loss?)))
            .collect();
        Convergence::from_curve(&curve, eps_act, step_cap)
    }

    /// Stage I's convergence in a run directory's `metrics.jsonl`; `None` when the file is
    /// missing or holds no Stage I validation (a run whose Stage I was copied from another).
    pub fn of_run(run: &RunLayout, eps_act: f32, step_cap: usize) -> Option<Self> {
        let text = std::fs::read_to_string(run.metrics()).ok()?;
        Convergence::of_metrics(&text, eps_act, step_cap)
    }

    /// The convergence known without a curve (from a checkpoint's trainer state): the steps and
    /// the final validation loss; no slope, so never flagged as still falling.
    pub fn from_final(steps: usize, final_val_loss: f64, eps_act: f32, step_cap: usize) -> Self {
        let reached_eps_act = (final_val_loss as f32) < eps_act;
        Convergence {
            eps_act,
            steps,
            step_cap,
            reached_eps_act,
            final_val_loss,
            slope_per_1000: None,
            fit_points: 0,
            projected_drop: None,
            not_converged: false,
        }
    }

    /// The line `cargo xtask train` prints after Stage I and every report carries, with a
    /// second `WARNING` line when Stage I did not converge.
    pub fn line(&self) -> String {
        let slope = match (self.slope_per_1000, self.projected_drop) {
            (Some(k), Some(d)) => format!(
                ", validation slope {k:+.5} per 1000 steps over the last fifth ({} points; \
                 {:+.1} % over another fifth)",
                self.fit_points,
                -100.0 * d
            ),
            (Some(k), None) => format!(
                ", validation slope {k:+.5} per 1000 steps over the last fifth ({} points)",
                self.fit_points
            ),
            _ => ", no validation curve in this run's metrics.jsonl (no slope)".into(),
        };
        let head = if self.reached_eps_act {
            format!(
                "Stage I convergence: reached eps_act {} at step {} of {}: final validation \
                 loss {:.5}",
                self.eps_act, self.steps, self.step_cap, self.final_val_loss
            )
        } else {
            format!(
                "Stage I convergence: did not reach eps_act {} in {} steps (cap {}): final \
                 validation loss {:.5}",
                self.eps_act, self.steps, self.step_cap, self.final_val_loss
            )
        };
        let mut s = head + &slope;
        if self.not_converged {
            s.push_str(&format!(
                "\nWARNING: Stage I has not converged: its validation loss is {:.1}x eps_act and \
                 still clearly falling (the fitted line would lower it by more than {:.0} % over \
                 another fifth of the steps); the paper trains Stage II on a converged policy, \
                 so raise stage1.optim.steps",
                self.final_val_loss / f64::from(self.eps_act).max(f64::MIN_POSITIVE),
                100.0 * STILL_FALLING
            ));
        }
        s
    }
}

/// The least-squares slope of `y` on `x` over `points` (per step); 0 when every step is equal.
fn least_squares_slope(points: &[(usize, f64)]) -> f64 {
    let n = points.len() as f64;
    let mx = points.iter().map(|&(s, _)| s as f64).sum::<f64>() / n;
    let my = points.iter().map(|&(_, v)| v).sum::<f64>() / n;
    let sxy: f64 = points
        .iter()
        .map(|&(s, v)| (s as f64 - mx) * (v - my))
        .sum();
    let sxx: f64 = points.iter().map(|&(s, _)| (s as f64 - mx).powi(2)).sum();
    if sxx > 0.0 { sxy / sxx } else { 0.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_slope_is_fitted_on_the_last_fifth_per_1000_steps() {
        // Flat at 1.0 until step 800, then falling 0.1 per 100 steps: only the tail counts.
        let curve: Vec<(usize, f64)> = (1..=10)
            .map(|k| {
                let s = 100 * k;
                (
                    s,
                    if s <= 800 {
                        1.0
                    } else {
                        1.0 - 0.001 * (s - 800) as f64
                    },
                )
            })
            .collect();
        let c = Convergence::from_curve(&curve, 0.002, 1000).expect("curve");
        assert_eq!(c.steps, 1000);
        assert_eq!(c.fit_points, 3, "steps 800, 900, 1000");
        let k = c.slope_per_1000.expect("slope");
        assert!((k + 1.0).abs() < 1e-9, "{k}");
        assert!((c.final_val_loss - 0.8).abs() < 1e-12);
        // -(-1.0 per 1000) * 200 steps / 0.8 = 25 %.
        assert!((c.projected_drop.expect("drop") - 0.25).abs() < 1e-9);
        assert!(!c.reached_eps_act && c.not_converged);
        assert!(c.line().contains("WARNING"), "{}", c.line());
    }

    #[test]
    fn a_flat_or_rising_tail_and_a_reached_eps_act_are_not_flagged() {
        let flat: Vec<(usize, f64)> = (1..=10).map(|k| (100 * k, 0.5)).collect();
        let c = Convergence::from_curve(&flat, 0.002, 1000).expect("curve");
        assert_eq!(c.slope_per_1000, Some(0.0));
        assert!(!c.reached_eps_act && !c.not_converged);
        assert!(!c.line().contains("WARNING"));
        // Falling by 1 % over another fifth: below the 2 % of "clearly".
        let gentle: Vec<(usize, f64)> = (1..=10)
            .map(|k| (100 * k, 1.0 - 0.00005 * (100 * k) as f64))
            .collect();
        let c = Convergence::from_curve(&gentle, 0.002, 1000).expect("curve");
        let d = c.projected_drop.expect("drop");
        assert!(d > 0.0 && d < STILL_FALLING, "{d}");
        assert!(!c.not_converged);
        // Below eps_act: stopped by the rule, never flagged even while falling.
        let steep = [(10, 0.01), (20, 0.001)];
        let c = Convergence::from_curve(&steep, 0.002, 100).expect("curve");
        assert!(c.reached_eps_act && !c.not_converged);
        assert!(c.line().contains("reached eps_act"));
    }

    #[test]
    fn metrics_lines_of_other_stages_and_training_steps_are_ignored() {
        let text = [
            r#"{"stage":"pretrain","step":3,"val_loss":9.0}"#,
            r#"{"stage":"stage1","step":1,"loss":0.9}"#,
            r#"{"stage":"stage1","step":3,"loss":0.8,"val_loss":0.6}"#,
            "not json",
            r#"{"stage":"stage1","step":6,"loss":0.7,"val_loss":0.4}"#,
            r#"{"stage":"stage2","step":6,"val_loss":2.0}"#,
        ]
        .join("\n");
        let c = Convergence::of_metrics(&text, 0.002, 6).expect("stage1 curve");
        assert_eq!((c.steps, c.fit_points), (6, 2));
        assert!((c.final_val_loss - 0.4).abs() < 1e-12);
        assert!((c.slope_per_1000.expect("slope") + 1000.0 * 0.2 / 3.0).abs() < 1e-9);
        assert!(Convergence::of_metrics(r#"{"stage":"stage2","step":1}"#, 0.1, 1).is_none());
        // One point: no slope, not flagged.
        let one = Convergence::of_metrics(r#"{"stage":"stage1","step":5,"val_loss":0.3}"#, 0.1, 5)
            .expect("one point");
        assert_eq!((one.slope_per_1000, one.fit_points), (None, 0));
        assert!(!one.not_converged);
    }

    #[test]
    fn an_old_report_field_without_the_optional_values_loads() {
        let c: Convergence = serde_json::from_str(
            r#"{"eps_act":0.002,"steps":6,"step_cap":6,"reached_eps_act":false,
                "final_val_loss":0.5,"not_converged":false}"#,
        )
        .expect("loads");
        assert_eq!((c.slope_per_1000, c.fit_points), (None, 0));
    }
}
