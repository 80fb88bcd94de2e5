//! # pdt-env
//!
//! The environments pdt simulates in real MuJoCo (3.17, stepped through mujoco-rs), SPEC.md §3,
//! behind one gymnasium-shaped [`Environment`] trait:
//! - [`env`]: HalfCheetah, Hopper, Walker2d (gymnasium v4/v5 semantics, bit-exact);
//! - [`maze`]: D4RL's maze2d (umaze, medium, large) and its waypoint layouts.
//!
//! Nothing here knows a policy: pdt-eval drives these envs with models, pdt-collect with
//! behaviour policies. This is the only crate with `unsafe`, at its FFI boundary (MuJoCo's log
//! handler); the physics goes through mujoco-rs's safe wrappers. The MuJoCo library and
//! gymnasium's robot XMLs come from the Python wheels `just setup` installs; nothing is
//! downloaded. Crates whose tests step MuJoCo use `rpath_tests.rs` as their build script.

pub mod env;
pub mod error;
pub mod maze;

pub use env::{
    EnvName, Environment, Robot, Step, Version, assets_dir, make, make_env, set_assets_dir,
};
pub use error::{EnvError, Result};
pub use maze::{Maze, MazeLayout};
