//! The gaze head `G_phi` of ActGaze: an MLP over the frozen policy's (detached) vision tokens and
//! a context vector, giving patch logits whose joint softmax over all views is the gaze map
//! `g_hat`; candidate scores (log-sum-exp over 2x2 blocks), `q_hat`, and the gaze loss
//! `L_gaze = - sum_v w_v sum_k q_{v,k} log q_hat_{v,k}` plus the camera-mass term.
//!
//! Architecture invariant: imports only `actgaze-core` and burn; it reads vision tokens as
//! tensors and knows nothing about the policy. (Implemented in the Stages II/III issue.)
