//! Training of ActGaze: the Stage I, II and III loops, counterfactual relevance estimation
//! `r_t(S)`, PCGrad, checkpoints, resume, run directories and metric logs.
//!
//! Architecture invariant: imports policy, gaze, vision, sim and core, never eval or xtask; the
//! run-directory layout it writes is defined in `actgaze_core::run` so that eval reads runs
//! without depending on this crate. (Implemented in the policy and Stages II/III issues.)
