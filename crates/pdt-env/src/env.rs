//! The environments, in gymnasium's shape: `reset(seed) -> obs`, `step(action) -> (obs,
//! reward, terminated, truncated)`, `set_state(qpos, qvel)`. Locomotion follows gymnasium's
//! MuJoCo envs line for line (SPEC.md §3; a conformance test replays gymnasium's own rollouts);
//! maze2d follows D4RL's point-maze (see [`crate::maze`]).

use std::path::PathBuf;

use pdt_data::EnvId;

use crate::error::{EnvError, Result};
use crate::kitchen::{Kitchen, KitchenOptions};
use crate::maze::{Maze, MazeLayout};
use crate::sim::{Sim, load_model};
use crate::{Environment, Info, InfoValue, ModelSource, Step};

/// gymnasium's v4 and v5 locomotion envs differ in the walker's XML and in whether the step that
/// falls over still earns the healthy reward (v4 does, as D4RL's gym-v3 data does).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Version {
    V4,
    V5,
}

/// An environment pdt can simulate: the data family plus, for locomotion, the gymnasium version.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EnvName {
    pub id: EnvId,
    pub version: Version,
}

impl EnvName {
    /// Accepts pdt's names (`hopper`, `hopper-v5`), gymnasium ids (`Hopper-v4`,
    /// `HalfCheetah-v5`) and D4RL names (`hopper-medium-replay-v2`, `maze2d-umaze-v1`).
    pub fn parse(name: &str) -> Result<EnvName> {
        let lower = name.to_ascii_lowercase();
        let unknown = || EnvError::UnknownEnv {
            name: name.to_string(),
            known: "halfcheetah, hopper, walker2d (each -v4 or -v5), maze2d-umaze, \
                    maze2d-medium, maze2d-large, FrankaKitchen-v1"
                .into(),
        };
        let id = match lower.starts_with("frankakitchen") {
            true => EnvId::Kitchen,
            false => EnvId::guess_from_file_name(&lower).ok_or_else(unknown)?,
        };
        // `-v5` selects gymnasium v5; D4RL's `-v2` (and everything else) means v4.
        let version = if lower.ends_with("-v5") {
            Version::V5
        } else {
            Version::V4
        };
        Ok(EnvName { id, version })
    }

    pub fn is_maze(self) -> bool {
        MazeLayout::of(self.id).is_some()
    }

    /// The gymnasium id (`Hopper-v4`) or D4RL id (`maze2d-umaze-v1`).
    pub fn display(self) -> String {
        let v = match self.version {
            Version::V4 => "v4",
            Version::V5 => "v5",
        };
        match self.id {
            EnvId::Halfcheetah => format!("HalfCheetah-{v}"),
            EnvId::Hopper => format!("Hopper-{v}"),
            EnvId::Walker2d => format!("Walker2d-{v}"),
            EnvId::Kitchen => crate::kitchen::NAME.into(),
            other => format!("{}-v1", other.name()),
        }
    }
}

/// Builds an environment by name (see [`EnvName::parse`]).
pub fn make(name: &str) -> Result<Box<dyn Environment>> {
    make_env(EnvName::parse(name)?)
}

pub fn make_env(name: EnvName) -> Result<Box<dyn Environment>> {
    if let Some(layout) = MazeLayout::of(name.id) {
        return Ok(Box::new(Maze::new(layout)?));
    }
    Ok(match name.id {
        EnvId::Halfcheetah => Box::new(Locomotion::new(Robot::HalfCheetah, name.version)?),
        EnvId::Hopper => Box::new(Locomotion::new(Robot::Hopper, name.version)?),
        EnvId::Walker2d => Box::new(Locomotion::new(Robot::Walker2d, name.version)?),
        // Datasets, training and evaluation: the paper's four tasks, rewarded as the data.
        EnvId::Kitchen => Box::new(Kitchen::new(KitchenOptions::paper())?),
        // Every maze has its layout, built above.
        EnvId::Maze2dUmaze | EnvId::Maze2dMedium | EnvId::Maze2dLarge => {
            return Err(EnvError::Unsupported {
                env: name.display(),
                what: "no maze layout".into(),
            });
        }
    })
}

/// An env as a shell steps it: any env through [`Environment`], or kitchen itself, whose
/// gymnasium-robotics observation and task lists the reference comparisons and pdt-py read.
pub enum MadeEnv {
    Any(Box<dyn Environment>),
    Kitchen(Box<Kitchen>),
}

impl MadeEnv {
    pub fn env(&self) -> &dyn Environment {
        match self {
            MadeEnv::Any(e) => e.as_ref(),
            MadeEnv::Kitchen(k) => k.as_ref(),
        }
    }

    pub fn env_mut(&mut self) -> &mut dyn Environment {
        match self {
            MadeEnv::Any(e) => e.as_mut(),
            MadeEnv::Kitchen(k) => k.as_mut(),
        }
    }

    pub fn kitchen(&self) -> Option<&Kitchen> {
        match self {
            MadeEnv::Kitchen(k) => Some(k),
            MadeEnv::Any(_) => None,
        }
    }
}

/// An env by name with FrankaKitchen-v1's keyword arguments, as gymnasium-robotics makes it
/// (its defaults when `options` is `None`, not the paper's kitchen [`make_env`] gives); other
/// envs take no options.
pub fn make_with(name: EnvName, options: Option<KitchenOptions>) -> Result<MadeEnv> {
    match (name.id, options) {
        (EnvId::Kitchen, options) => Ok(MadeEnv::Kitchen(Box::new(Kitchen::new(
            options.unwrap_or_default(),
        )?))),
        (_, None) => Ok(MadeEnv::Any(make_env(name)?)),
        (_, Some(_)) => Err(EnvError::Unsupported {
            env: name.display(),
            what: "takes no options: they are FrankaKitchen-v1's keyword arguments".into(),
        }),
    }
}

/// Where a host program found the robot XMLs (the Python package: the installed gymnasium).
static HOST_ASSETS: std::sync::Mutex<Option<PathBuf>> = std::sync::Mutex::new(None);

/// Tells [`assets_dir`] where the host program found gymnasium's robot XMLs.
pub fn set_assets_dir(dir: PathBuf) {
    if let Ok(mut slot) = HOST_ASSETS.lock() {
        *slot = Some(dir);
    }
}

/// The directory with gymnasium's robot XMLs: `PDT_ASSETS`, else the one the host set
/// ([`set_assets_dir`]), else the gymnasium wheel installed beside the MuJoCo library this
/// binary was linked against.
pub fn assets_dir() -> Result<PathBuf> {
    let mut looked = Vec::new();
    let host = HOST_ASSETS.lock().ok().and_then(|d| d.clone());
    let candidates = std::env::var_os("PDT_ASSETS")
        .map(PathBuf::from)
        .into_iter()
        .chain(host)
        .chain(std::iter::once(PathBuf::from(env!("PDT_BUILD_ASSETS"))));
    for dir in candidates {
        if dir.join("hopper.xml").is_file() {
            return Ok(dir);
        }
        looked.push(dir.display().to_string());
    }
    Err(EnvError::AssetsMissing {
        looked: format!("looked in {}", looked.join(", ")),
    })
}

/// The three locomotion robots.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Robot {
    HalfCheetah,
    Hopper,
    Walker2d,
}

/// HalfCheetah, Hopper and Walker2d as gymnasium 1.4.0 defines them (v4 and v5).
pub struct Locomotion {
    robot: Robot,
    id: EnvId,
    version: Version,
    /// `Hopper-v4`: fixed, and needed by every error message, so built once.
    name: String,
    sim: Sim,
    frame_skip: usize,
    /// gymnasium's `info` of the last reset or step.
    info: Info,
    /// The robot's XML.
    xml: PathBuf,
}

impl Locomotion {
    pub fn new(robot: Robot, version: Version) -> Result<Locomotion> {
        let xml = match (robot, version) {
            (Robot::HalfCheetah, _) => "half_cheetah.xml",
            (Robot::Hopper, _) => "hopper.xml",
            (Robot::Walker2d, Version::V4) => "walker2d.xml",
            (Robot::Walker2d, Version::V5) => "walker2d_v5.xml",
        };
        let xml = assets_dir()?.join(xml);
        let model = load_model(&xml)?;
        let frame_skip = match robot {
            Robot::HalfCheetah => 5,
            Robot::Hopper | Robot::Walker2d => 4,
        };
        let id = match robot {
            Robot::HalfCheetah => EnvId::Halfcheetah,
            Robot::Hopper => EnvId::Hopper,
            Robot::Walker2d => EnvId::Walker2d,
        };
        Ok(Locomotion {
            robot,
            id,
            version,
            name: EnvName { id, version }.display(),
            sim: Sim::new(model, id.max_episode_steps()),
            frame_skip,
            info: Vec::new(),
            xml,
        })
    }

    fn obs(&self) -> Vec<f64> {
        let qpos = self.sim.data.qpos();
        let qvel = self.sim.data.qvel();
        let clip = self.robot != Robot::HalfCheetah;
        qpos[1..]
            .iter()
            .copied()
            .chain(
                qvel.iter()
                    .map(|&v| if clip { v.clamp(-10.0, 10.0) } else { v }),
            )
            .collect()
    }

    fn is_healthy(&self) -> bool {
        let qpos = self.sim.data.qpos();
        let (z, angle) = (qpos[1], qpos[2]);
        match self.robot {
            Robot::HalfCheetah => true,
            Robot::Hopper => {
                let state_ok = qpos[2..]
                    .iter()
                    .chain(self.sim.data.qvel())
                    .all(|&x| -100.0 < x && x < 100.0);
                state_ok && 0.7 < z && z < f64::INFINITY && -0.2 < angle && angle < 0.2
            }
            Robot::Walker2d => 0.8 < z && z < 2.0 && -1.0 < angle && angle < 1.0,
        }
    }

    /// `qpos[1] - init_qpos[1]`: v5's `z_distance_from_origin`.
    fn z_distance(&self) -> f64 {
        self.sim.data.qpos()[1] - self.sim.init_qpos[1]
    }

    /// gymnasium's `_get_reset_info`: v4's is empty, v5's the position.
    fn reset_info(&self) -> Info {
        let x = InfoValue::F64(self.sim.data.qpos()[0]);
        match (self.version, self.robot) {
            (Version::V4, _) => Vec::new(),
            (Version::V5, Robot::HalfCheetah) => vec![("x_position", x)],
            (Version::V5, _) => vec![
                ("x_position", x),
                ("z_distance_from_origin", InfoValue::F64(self.z_distance())),
            ],
        }
    }

    fn ctrl_cost_weight(&self) -> f32 {
        match self.robot {
            Robot::HalfCheetah => 0.1,
            Robot::Hopper | Robot::Walker2d => 1e-3,
        }
    }
}

impl Environment for Locomotion {
    fn name(&self) -> String {
        self.name.clone()
    }

    fn obs_dim(&self) -> usize {
        self.sim.nq() - 1 + self.sim.nv()
    }

    fn act_dim(&self) -> usize {
        self.sim.data.ctrl().len()
    }

    fn dt(&self) -> f64 {
        self.sim.timestep() * self.frame_skip as f64
    }

    fn action_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        self.sim.ctrl_range()
    }

    fn max_episode_steps(&self) -> usize {
        self.id.max_episode_steps()
    }

    fn reset(&mut self, seed: Option<u64>) -> Vec<f64> {
        self.sim.begin(seed);
        let (nq, nv) = (self.sim.nq(), self.sim.nv());
        let (qpos, qvel) = match self.robot {
            Robot::HalfCheetah => {
                let noise = self.sim.uniform(nq, 0.1);
                let vnoise = self.sim.normal(nv, 0.1);
                (noise, vnoise)
            }
            Robot::Hopper | Robot::Walker2d => {
                let noise = self.sim.uniform(nq, 5e-3);
                let vnoise = self.sim.uniform(nv, 5e-3);
                (noise, vnoise)
            }
        };
        let plus = |base: &[f64], noise: &[f64]| -> Vec<f64> {
            base.iter().zip(noise).map(|(a, b)| a + b).collect()
        };
        let qpos = plus(&self.sim.init_qpos, &qpos);
        let qvel = plus(&self.sim.init_qvel, &qvel);
        // Lengths come from the model itself, so this cannot fail.
        let _ = self.sim.set_state(&self.name, &qpos, &qvel);
        self.info = self.reset_info();
        self.obs()
    }

    fn step(&mut self, action: &[f32]) -> Result<Step> {
        self.sim.check_action(&self.name, action)?;
        let x_before = self.sim.data.qpos()[0];
        self.sim
            .simulate(&self.name, action, self.frame_skip, true)?;
        let x_after = self.sim.data.qpos()[0];
        let x_velocity = (x_after - x_before) / self.dt();
        // numpy computes `w * sum(square(a))` in float32 for a float32 action, summing in order.
        let squares = action.iter().fold(0.0f32, |s, &a| s + a * a);
        let ctrl_cost32 = self.ctrl_cost_weight() * squares;
        let ctrl_cost = f64::from(ctrl_cost32);
        let forward_reward = x_velocity;
        let healthy = self.is_healthy();
        let healthy_reward = match self.version {
            Version::V4 => 1.0,
            Version::V5 => f64::from(u8::from(healthy)),
        };
        let (reward, terminated) = match self.robot {
            Robot::HalfCheetah => (forward_reward - ctrl_cost, false),
            Robot::Hopper | Robot::Walker2d => {
                ((forward_reward + healthy_reward) - ctrl_cost, !healthy)
            }
        };
        let (x, v) = (InfoValue::F64(x_after), InfoValue::F64(x_velocity));
        let (forward, ctrl) = (InfoValue::F64(forward_reward), InfoValue::F32(-ctrl_cost32));
        self.info = match (self.version, self.robot) {
            (Version::V4, Robot::HalfCheetah) => vec![
                ("x_position", x),
                ("x_velocity", v),
                ("reward_run", forward),
                ("reward_ctrl", ctrl),
            ],
            (Version::V4, _) => vec![("x_position", x), ("x_velocity", v)],
            (Version::V5, Robot::HalfCheetah) => vec![
                ("x_position", x),
                ("x_velocity", v),
                ("reward_forward", forward),
                ("reward_ctrl", ctrl),
            ],
            (Version::V5, _) => vec![
                ("x_position", x),
                ("z_distance_from_origin", InfoValue::F64(self.z_distance())),
                ("x_velocity", v),
                ("reward_forward", forward),
                ("reward_ctrl", ctrl),
                ("reward_survive", InfoValue::F64(healthy_reward)),
            ],
        };
        let truncated = self.sim.finish(terminated);
        Ok(Step {
            obs: self.obs(),
            reward,
            terminated,
            truncated,
        })
    }

    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>> {
        self.sim.set_state(&self.name, qpos, qvel)?;
        Ok(self.obs())
    }

    fn qpos(&self) -> Vec<f64> {
        self.sim.data.qpos().to_vec()
    }

    fn qvel(&self) -> Vec<f64> {
        self.sim.data.qvel().to_vec()
    }

    fn info(&self) -> Info {
        self.info.clone()
    }

    fn set_time_limit(&mut self, steps: Option<usize>) {
        self.sim.time_limit = steps;
    }

    fn model_source(&self) -> ModelSource {
        ModelSource::File(self.xml.clone())
    }
}
