//! # pdt-env
//!
//! The environments pdt simulates in real MuJoCo (3.17, stepped through mujoco-rs), SPEC.md §3,
//! behind one gymnasium-shaped [`Environment`] trait:
//! - [`env`]: HalfCheetah, Hopper, Walker2d (gymnasium v4/v5 semantics, bit-exact);
//! - [`maze`]: D4RL's maze2d (umaze, medium, large) and its waypoint layouts;
//! - [`kitchen`]: FrankaKitchen-v1 (gymnasium-robotics 1.4.2, bit-exact, its noise included).
//!
//! Nothing here knows a policy: pdt-eval drives these envs with models, pdt-collect with
//! behaviour policies. This is the only crate with `unsafe`, at its FFI boundary (MuJoCo's log
//! handler, in the private `sim` module both kinds of env build on); the physics goes through
//! mujoco-rs's safe wrappers. The MuJoCo library and gymnasium's robot XMLs come from the Python
//! wheels `just setup` installs; nothing is downloaded. Crates whose tests step MuJoCo use `rpath_tests.rs` as their build script.

pub mod env;
pub mod error;
pub mod kitchen;
pub mod maze;
mod numpy_rng;
mod sim;

pub use env::{
    EnvName, MadeEnv, Robot, Version, assets_dir, make, make_env, make_with, set_assets_dir,
};
pub use error::{EnvError, Result};
pub use kitchen::{Kitchen, KitchenOptions};
pub use maze::{Maze, MazeLayout};
pub use numpy_rng::NumpyRng;

/// What one `step` returns (gymnasium's tuple without `info`).
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    pub obs: Vec<f64>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
}

/// One value of a step's `info`: gymnasium's envs give `reward_ctrl` as float32 (a float32
/// action's cost) and the rest as float64, and a vector env's info arrays take that dtype.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum InfoValue {
    F64(f64),
    F32(f32),
}

/// Where an env's MuJoCo model comes from: what a renderer outside pdt loads to draw the env's
/// state (pdt-py draws frames with the `mujoco` package from a copy of qpos and qvel).
#[derive(Clone, Debug, PartialEq)]
pub enum ModelSource {
    File(std::path::PathBuf),
    Xml(String),
}

/// A step's or a reset's `info`, in gymnasium's key order.
pub type Info = Vec<(&'static str, InfoValue)>;

/// One environment in gymnasium's shape.
pub trait Environment: Send {
    /// The env's name (`Hopper-v4`).
    fn name(&self) -> String;
    fn obs_dim(&self) -> usize;
    fn act_dim(&self) -> usize;
    /// Seconds per `step` (timestep x frame skip).
    fn dt(&self) -> f64;
    /// The action space: per-dimension lower and upper bounds (the actuators' control ranges).
    fn action_bounds(&self) -> (Vec<f64>, Vec<f64>);
    /// Steps after which an episode is truncated.
    fn max_episode_steps(&self) -> usize;
    /// Starts an episode. `Some(seed)` reseeds the reset noise; `None` continues its stream.
    fn reset(&mut self, seed: Option<u64>) -> Vec<f64>;
    /// Advances one step. Errors on a wrong-length or non-finite action, on MuJoCo instability
    /// warnings, and after the episode ended.
    fn step(&mut self, action: &[f32]) -> Result<Step>;
    /// Sets the physics state and returns the observation it gives (gymnasium's `set_state`,
    /// then `_get_obs`).
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>>;
    fn qpos(&self) -> Vec<f64>;
    fn qvel(&self) -> Vec<f64>;
    /// The tasks done so far this episode, in the order they were done, for envs that have
    /// tasks (kitchen); `None` for the others.
    fn task_completions(&self) -> Option<Vec<&'static str>> {
        None
    }
    /// The numbers gymnasium 1.4.0's env of the same id puts in `info` after the last `reset`
    /// or `step` (`x_position`, `reward_run`, ...); empty where it puts none (D4RL's maze2d).
    /// Kitchen's task lists are [`Kitchen`]'s own.
    fn info(&self) -> Info {
        Vec::new()
    }
    /// After how many steps the env truncates an episode itself: `Some(n)` (by default
    /// [`Environment::max_episode_steps`], as `gymnasium.make` sets `TimeLimit`), or `None` to
    /// leave it to a wrapper, as gymnasium's envs leave it to `TimeLimit`.
    fn set_time_limit(&mut self, steps: Option<usize>);
    /// The model this env simulates.
    fn model_source(&self) -> ModelSource;
}
