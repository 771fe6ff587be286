//! Learning-rate schedule: linear warm-up to the peak, then cosine decay to 10% of it.

use actgaze_core::config::OptimConfig;

/// Fraction of the peak learning rate reached at the end of the cosine decay.
pub const FINAL_LR_FRACTION: f64 = 0.1;

/// The learning rate of optimization step `step` (0-based) of a stage.
pub fn learning_rate(step: usize, cfg: &OptimConfig) -> f64 {
    let peak = cfg.lr;
    if step < cfg.warmup_steps {
        return peak * (step + 1) as f64 / cfg.warmup_steps as f64;
    }
    let decay_steps = cfg.steps.saturating_sub(cfg.warmup_steps).max(1);
    let progress = ((step - cfg.warmup_steps) as f64 / decay_steps as f64).min(1.0);
    let cosine = 0.5 * (1.0 + (std::f64::consts::PI * progress).cos());
    peak * (FINAL_LR_FRACTION + (1.0 - FINAL_LR_FRACTION) * cosine)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> OptimConfig {
        OptimConfig {
            steps: 100,
            warmup_steps: 10,
            lr: 1e-3,
            ..OptimConfig::default()
        }
    }

    #[test]
    fn warms_up_linearly_then_decays_to_the_floor() {
        let c = cfg();
        assert!((learning_rate(0, &c) - 1e-4).abs() < 1e-12);
        assert!((learning_rate(9, &c) - 1e-3).abs() < 1e-12);
        assert!((learning_rate(10, &c) - 1e-3).abs() < 1e-12);
        assert!((learning_rate(100, &c) - 1e-4).abs() < 1e-12);
        let mut prev = f64::INFINITY;
        for s in 10..100 {
            let lr = learning_rate(s, &c);
            assert!(lr <= prev && lr >= 1e-4 - 1e-15);
            prev = lr;
        }
    }

    #[test]
    fn no_warmup_starts_at_the_peak() {
        let c = OptimConfig {
            warmup_steps: 0,
            ..cfg()
        };
        assert!((learning_rate(0, &c) - 1e-3).abs() < 1e-12);
    }
}
