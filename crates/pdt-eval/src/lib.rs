//! # pdt-eval
//!
//! MuJoCo environments stepped through mujoco-rs, rollouts and D4RL scores (issue 4). The
//! only crate allowed `unsafe`, at its FFI boundary. Empty until that issue lands.
