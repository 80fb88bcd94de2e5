//! FrankaKitchen-v1 as gymnasium-robotics 1.4.2 steps it (SPEC.md §11), on the scene its wheel
//! installs (`gymnasium_robotics/envs/assets/kitchen_franka/`, Apache-2.0, loaded where it
//! lies).
//!
//! One step, as `FrankaRobot.step` and `KitchenEnv.step`: the action clipped to [-1, 1] and
//! scaled x 2 (rad/s), clipped to the velocity bounds; the position target is the *noisy* last
//! observed robot qpos plus velocity x dt, clipped to `franka_config.xml`'s `pos_bound`; 40
//! substeps of the 9 position actuators, then `mj_rnePostConstraint`. The observation's noise
//! comes from numpy's generator stream ([`NumpyRng`]) in the reference's order: robot qpos 9,
//! robot qvel 9, object qpos 21 (scaled by `pos_noise_amp[8:]`, the reference's off-by-one),
//! object qvel 20. Because the next target reads the noisy qpos, equal noise is what makes the
//! trajectories equal.
//!
//! Two views of one observation: gymnasium-robotics' 59-dim `observation` ([`Kitchen::observation`];
//! its dict's goals are [`Kitchen::achieved_goal`] and [`Kitchen::tasks`]), and D4RL's 60-dim
//! layout, what [`Environment`] returns for datasets and training: robot qpos 9, object qpos 21,
//! and a 30-dim goal with each task's target at its qpos indices.
//!
//! [`Kinematics`] gives scripted controllers (pdt-collect's) the arm's forward kinematics and
//! Jacobian on a scratch copy of the scene, so planning never touches the env's own state.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use mujoco_rs::prelude::*;

use crate::error::{EnvError, Result};
use crate::numpy_rng::NumpyRng;
use crate::sim::{Sim, load_model};
use crate::{Environment, ModelSource, Step};

pub use pdt_data::kitchen::{BONUS_THRESH, KitchenReward, TARGET_ORDER, TASKS};
use pdt_data::kitchen::{Labeller, within_reach};

/// gymnasium-robotics' id.
pub const NAME: &str = "FrankaKitchen-v1";

const FRAME_SKIP: usize = 40;
const ROBOT: usize = 9;
/// The arm's joints (the robot's other two are the fingers).
pub const ARM: usize = 7;
/// The scene's qpos and qvel sizes (the kettle is a free joint: 7 qpos, 6 dofs).
const NQ: usize = 30;
const NV: usize = 29;
/// D4RL's flat layout: robot qpos 9 + object qpos 21 + goal 30.
pub const D4RL_OBS_DIM: usize = ROBOT + (NQ - ROBOT) + NQ;
/// gymnasium-robotics' `observation`: robot qpos, qvel 9 each, object qpos 21, qvel 20.
pub const OBSERVATION_DIM: usize = 2 * ROBOT + (NQ - ROBOT) + (NV - ROBOT);

/// `KitchenEnv.__init__`'s robot pose; every object at rest.
const INIT_QPOS: [f64; NQ] = [
    1.48388023e-01,
    -1.76848573e00,
    1.84390296e00,
    -2.47685760e00,
    2.60252026e-01,
    7.12533105e-01,
    1.59515394e00,
    4.79267505e-02,
    3.71350919e-02,
    -2.66279850e-04,
    -5.18043486e-05,
    3.12877220e-05,
    -4.51199853e-05,
    -3.90842156e-06,
    -4.22629655e-05,
    6.28065475e-05,
    4.04984708e-05,
    4.62730939e-04,
    -2.26906415e-04,
    -4.65501369e-04,
    -6.44129196e-03,
    -1.77048263e-03,
    1.08009684e-03,
    -2.69397440e-01,
    3.50383255e-01,
    1.61944683e00,
    1.00618764e00,
    4.06395120e-03,
    -6.62095997e-03,
    -2.68278933e-04,
];

/// gymnasium-robotics' `FrankaKitchen-v1` keyword arguments (JSON or Python keywords, by the
/// same names; `max_episode_steps` is `gymnasium.make`'s).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KitchenOptions {
    pub tasks_to_complete: Vec<String>,
    pub robot_noise_ratio: f64,
    pub object_noise_ratio: f64,
    pub remove_task_when_completed: bool,
    pub terminate_on_tasks_completed: bool,
    pub max_episode_steps: usize,
    /// pdt's, not gymnasium-robotics': the reward as a dataset's labels count it
    /// (`pdt_data::kitchen::KitchenReward`, over the env's tasks in the order given); `None`
    /// is the reference's (+1 per task within reach, once if tasks are removed).
    pub reward: Option<KitchenReward>,
}

impl Default for KitchenOptions {
    fn default() -> Self {
        KitchenOptions {
            tasks_to_complete: TASKS.iter().map(|t| t.0.to_string()).collect(),
            robot_noise_ratio: 0.01,
            object_noise_ratio: 0.0005,
            remove_task_when_completed: true,
            terminate_on_tasks_completed: true,
            max_episode_steps: 280,
            reward: None,
        }
    }
}

impl KitchenOptions {
    /// The paper's kitchen (Table 1's kitchen-partial): the four target tasks in their order,
    /// rewarded as its data are labelled by default, +1 as the next one completes.
    pub fn paper() -> KitchenOptions {
        KitchenOptions {
            tasks_to_complete: TARGET_ORDER.iter().map(|t| t.to_string()).collect(),
            reward: Some(KitchenReward::Ordered),
            ..KitchenOptions::default()
        }
    }
}

/// `franka_config.xml`: per qpos index (of the first nv), bounds and noise amplitudes.
struct Config {
    pos_bound: Vec<[f64; 2]>,
    vel_bound: Vec<[f64; 2]>,
    pos_noise_amp: Vec<f64>,
    vel_noise_amp: Vec<f64>,
}

impl Config {
    fn read(path: &Path, nv: usize) -> Result<Config> {
        let bad = |detail: String| EnvError::Model {
            path: path.to_path_buf(),
            detail,
        };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let doc = roxmltree::Document::parse(&text).map_err(|e| bad(e.to_string()))?;
        let mut c = Config {
            pos_bound: Vec::new(),
            vel_bound: Vec::new(),
            pos_noise_amp: Vec::new(),
            vel_noise_amp: Vec::new(),
        };
        for i in 0..nv {
            let tag = format!("qpos{i}");
            let node = doc
                .root_element()
                .children()
                .find(|n| n.has_tag_name(tag.as_str()))
                .ok_or_else(|| bad(format!("no <{tag}>")))?;
            // `np.array(value.split(), dtype=float)`, as `read_config_from_node` reads it.
            let floats = |attr: &str| -> Result<Vec<f64>> {
                let v = node
                    .attribute(attr)
                    .ok_or_else(|| bad(format!("<{tag}> has no {attr}")))?;
                v.split_whitespace()
                    .map(|x| x.parse::<f64>())
                    .collect::<std::result::Result<Vec<_>, _>>()
                    .map_err(|e| bad(format!("<{tag}> {attr}={v:?}: {e}")))
            };
            let pair = |attr: &str| -> Result<[f64; 2]> {
                match floats(attr)?[..] {
                    [lo, hi] => Ok([lo, hi]),
                    _ => Err(bad(format!("<{tag}> {attr} is not two numbers"))),
                }
            };
            let first = |attr: &str| -> Result<f64> {
                floats(attr)?
                    .first()
                    .copied()
                    .ok_or_else(|| bad(format!("<{tag}> {attr} is empty")))
            };
            c.pos_bound.push(pair("pos_bound")?);
            c.vel_bound.push(pair("vel_bound")?);
            c.pos_noise_amp.push(first("pos_noise_amp")?);
            c.vel_noise_amp.push(first("vel_noise_amp")?);
        }
        Ok(c)
    }
}

/// The kitchen scene's directory: `PDT_KITCHEN_ASSETS`, else the gymnasium-robotics wheel
/// installed beside gymnasium (whose robot XMLs [`crate::assets_dir`] finds).
pub fn kitchen_assets_dir() -> Result<PathBuf> {
    if let Some(dir) = std::env::var_os("PDT_KITCHEN_ASSETS") {
        return Ok(PathBuf::from(dir));
    }
    let gym = crate::assets_dir()?;
    // site-packages/gymnasium/envs/mujoco/assets -> site-packages
    let site = gym.ancestors().nth(4).unwrap_or(Path::new("/"));
    let dir = site.join("gymnasium_robotics/envs/assets/kitchen_franka");
    if dir.join("kitchen_assets/kitchen_env_model.xml").is_file() {
        return Ok(dir);
    }
    Err(EnvError::Unsupported {
        env: NAME.into(),
        what: format!(
            "its scene comes from gymnasium-robotics 1.4.2, not found in {} (pip install \
             gymnasium-robotics==1.4.2, or set PDT_KITCHEN_ASSETS to its \
             envs/assets/kitchen_franka)",
            site.display()
        ),
    })
}

/// FrankaKitchen-v1.
pub struct Kitchen {
    sim: Sim,
    cfg: Config,
    opts: KitchenOptions,
    rng: NumpyRng,
    /// Indices into [`TASKS`]: the env's goal (its `tasks_to_complete`, duplicates dropped).
    goal: Vec<usize>,
    remaining: Vec<usize>,
    step_done: Vec<usize>,
    episode_done: Vec<usize>,
    /// `opts.reward`'s rule over the goal's tasks, when the env is rewarded as data are.
    labels: Option<Labeller>,
    last_robot_qpos: [f64; ROBOT],
    /// The scene's XML (for renderers outside pdt).
    xml: PathBuf,
    observation: Vec<f64>,
    dt: f64,
}

impl Kitchen {
    pub fn new(opts: KitchenOptions) -> Result<Kitchen> {
        let mut goal = Vec::new();
        for name in &opts.tasks_to_complete {
            let i =
                TASKS
                    .iter()
                    .position(|t| t.0 == name)
                    .ok_or_else(|| EnvError::Unsupported {
                        env: NAME.into(),
                        what: format!(
                            "no task {name:?}; the tasks are {}",
                            TASKS.map(|t| format!("{:?}", t.0)).join(", ")
                        ),
                    })?;
            if !goal.contains(&i) {
                goal.push(i);
            }
        }
        let dir = kitchen_assets_dir()?;
        let xml = dir.join("kitchen_assets/kitchen_env_model.xml");
        let model = load_model(&xml)?;
        let sim = Sim::new(model, opts.max_episode_steps);
        if (sim.nq(), sim.nv(), sim.ctrl_range().0.len()) != (NQ, NV, ROBOT) {
            return Err(EnvError::Model {
                path: dir,
                detail: format!(
                    "nq {} nv {} nu {}, not gymnasium-robotics 1.4.2's 30, 29, 9",
                    sim.nq(),
                    sim.nv(),
                    sim.ctrl_range().0.len()
                ),
            });
        }
        let cfg = Config::read(&dir.join("franka_assets/franka_config.xml"), NV)?;
        let dt = sim.timestep() * FRAME_SKIP as f64;
        let labels = opts.reward.map(|rule| Labeller::new(rule, goal.clone()));
        let mut env = Kitchen {
            sim,
            cfg,
            opts,
            rng: NumpyRng::new(0),
            remaining: goal.clone(),
            goal,
            step_done: Vec::new(),
            episode_done: Vec::new(),
            labels,
            last_robot_qpos: [0.0; ROBOT],
            observation: vec![0.0; OBSERVATION_DIM],
            dt,
            xml,
        };
        env.reset(Some(0));
        Ok(env)
    }

    /// gymnasium-robotics' `observation` (59).
    pub fn observation(&self) -> &[f64] {
        &self.observation
    }

    /// Each of the env's tasks, in the order it was given them: its name, its qpos now,
    /// noise-free (`achieved_goal`), and its goal (`desired_goal`).
    pub fn goals(&self) -> Vec<(&'static str, Vec<f64>, &'static [f64])> {
        let qpos = self.sim.data.qpos();
        self.goal
            .iter()
            .map(|&i| {
                let (name, idx, goal) = TASKS[i];
                (name, idx.iter().map(|&j| qpos[j]).collect(), goal)
            })
            .collect()
    }

    /// `info["tasks_to_complete"]`, `["step_task_completions"]`, `["episode_task_completions"]`.
    pub fn tasks_to_complete(&self) -> Vec<&'static str> {
        self.remaining.iter().map(|&i| TASKS[i].0).collect()
    }

    pub fn step_task_completions(&self) -> Vec<&'static str> {
        self.step_done.iter().map(|&i| TASKS[i].0).collect()
    }

    pub fn episode_task_completions(&self) -> Vec<&'static str> {
        self.episode_done.iter().map(|&i| TASKS[i].0).collect()
    }

    /// The scene's kinematics on a scratch copy of its data, at the env's current state.
    pub fn kinematics(&self) -> Result<Kinematics> {
        Kinematics::new(self.sim.data.clone())
    }

    /// `FrankaRobot._get_obs` then `KitchenEnv._get_obs`: the draws in the reference's order.
    fn observe(&mut self) {
        let (r, o) = (self.opts.robot_noise_ratio, self.opts.object_noise_ratio);
        let c = &self.cfg;
        let (qpos, qvel) = (self.sim.data.qpos(), self.sim.data.qvel());
        let obs = &mut self.observation;
        for i in 0..ROBOT {
            obs[i] = qpos[i] + r * c.pos_noise_amp[i] * self.rng.uniform(-1.0, 1.0);
        }
        for i in 0..ROBOT {
            obs[ROBOT + i] = qvel[i] + r * c.vel_noise_amp[i] * self.rng.uniform(-1.0, 1.0);
        }
        self.last_robot_qpos.copy_from_slice(&obs[..ROBOT]);
        let at = 2 * ROBOT;
        for (k, j) in (ROBOT..NQ).enumerate() {
            // pos_noise_amp[8:], as the reference slices it (one before the objects' own).
            obs[at + k] = qpos[j] + o * c.pos_noise_amp[j - 1] * self.rng.uniform(-1.0, 1.0);
        }
        let at = at + NQ - ROBOT;
        for (k, j) in (ROBOT..NV).enumerate() {
            obs[at + k] = qvel[j] + o * c.vel_noise_amp[j] * self.rng.uniform(-1.0, 1.0);
        }
    }

    /// D4RL's 60: robot qpos, object qpos (both noisy), each goal task's target at its indices.
    fn d4rl_obs(&self) -> Vec<f64> {
        let mut out = Vec::with_capacity(D4RL_OBS_DIM);
        out.extend_from_slice(&self.observation[..ROBOT]);
        out.extend_from_slice(&self.observation[2 * ROBOT..2 * ROBOT + NQ - ROBOT]);
        let mut goal = [0.0; NQ];
        for &i in &self.goal {
            for (&j, &g) in TASKS[i].1.iter().zip(TASKS[i].2) {
                goal[j] = g;
            }
        }
        out.extend_from_slice(&goal);
        out
    }
}

impl Environment for Kitchen {
    fn name(&self) -> String {
        NAME.into()
    }

    fn obs_dim(&self) -> usize {
        D4RL_OBS_DIM
    }

    fn act_dim(&self) -> usize {
        ROBOT
    }

    fn dt(&self) -> f64 {
        self.dt
    }

    fn action_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![-1.0; ROBOT], vec![1.0; ROBOT])
    }

    fn set_time_limit(&mut self, steps: Option<usize>) {
        self.sim.time_limit = steps;
    }

    fn model_source(&self) -> ModelSource {
        ModelSource::File(self.xml.clone())
    }

    fn max_episode_steps(&self) -> usize {
        self.opts.max_episode_steps
    }

    /// gymnasium-robotics' reset: `mj_resetData`, the init pose with zero velocities, then the
    /// noisy observation. Never seeded: numpy's stream for seed 0.
    fn reset(&mut self, seed: Option<u64>) -> Vec<f64> {
        if let Some(seed) = seed {
            self.rng = NumpyRng::new(u128::from(seed));
        }
        self.sim.begin(None);
        let _ = self.sim.set_state(NAME, &INIT_QPOS, &[0.0; NV]);
        self.observe();
        self.remaining = self.goal.clone();
        self.step_done.clear();
        self.episode_done.clear();
        if let Some(labels) = &mut self.labels {
            labels.reset();
        }
        self.d4rl_obs()
    }

    fn step(&mut self, action: &[f32]) -> Result<Step> {
        let env = NAME;
        self.sim.check_action(env, action)?;
        let c = &self.cfg;
        let mut ctrl = [0.0; ROBOT];
        for i in 0..ROBOT {
            // act_mid + clip(a, -1, 1) * act_rng, clipped to the velocity bounds.
            let vel = (0.0 + f64::from(action[i]).clamp(-1.0, 1.0) * 2.0)
                .clamp(c.vel_bound[i][0], c.vel_bound[i][1]);
            ctrl[i] = (self.last_robot_qpos[i] + vel * self.dt)
                .clamp(c.pos_bound[i][0], c.pos_bound[i][1]);
        }
        self.sim.simulate_ctrl(env, &ctrl, FRAME_SKIP, true)?;
        self.observe();
        let qpos = self.sim.data.qpos();
        let done = |task: usize| within_reach(task, |j| qpos[j]);
        self.step_done = self
            .remaining
            .iter()
            .copied()
            .filter(|&i| done(i))
            .collect();
        let reward = match &mut self.labels {
            None => self.step_done.len() as f64,
            Some(labels) => labels.reward(done),
        };
        if self.opts.remove_task_when_completed {
            self.remaining.retain(|i| !self.step_done.contains(i));
        }
        for &i in &self.step_done {
            if !self.episode_done.contains(&i) {
                self.episode_done.push(i);
            }
        }
        let terminated =
            self.opts.terminate_on_tasks_completed && self.episode_done.len() == self.goal.len();
        let truncated = self.sim.finish(terminated);
        Ok(Step {
            obs: self.d4rl_obs(),
            reward,
            terminated,
            truncated,
        })
    }

    /// The state, then the noisy observation it gives (the next step's target reads it).
    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>> {
        self.sim.set_state(NAME, qpos, qvel)?;
        self.observe();
        Ok(self.d4rl_obs())
    }

    fn qpos(&self) -> Vec<f64> {
        self.sim.data.qpos().to_vec()
    }

    fn qvel(&self) -> Vec<f64> {
        self.sim.data.qvel().to_vec()
    }

    fn task_completions(&self) -> Option<Vec<&'static str>> {
        Some(self.episode_task_completions())
    }
}

/// A frame in world coordinates: its origin, and its rotation as MuJoCo stores it (row-major;
/// column `i` is the frame's axis `i`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    pub pos: [f64; 3],
    pub rot: [[f64; 3]; 3],
}

/// The kitchen's forward kinematics on scratch data: where the end effector, a site or a joint's
/// anchor is at any qpos, and the end effector's Jacobian over the arm's joints.
pub struct Kinematics {
    data: MjData<Arc<MjModel>>,
    end_effector: usize,
}

impl Kinematics {
    fn new(data: MjData<Arc<MjModel>>) -> Result<Kinematics> {
        let end_effector = site_id(&data, "end_effector")?;
        let mut k = Kinematics { data, end_effector };
        k.data.kinematics();
        k.data.com_pos();
        Ok(k)
    }

    /// Places the scene at `qpos` (30) and computes every frame (`mj_kinematics`, `mj_comPos`).
    pub fn set(&mut self, qpos: &[f64]) {
        let n = self.data.qpos().len().min(qpos.len());
        self.data.qpos_mut()[..n].copy_from_slice(&qpos[..n]);
        self.data.kinematics();
        self.data.com_pos();
    }

    /// The `end_effector` site, between the fingertips.
    pub fn end_effector(&self) -> Frame {
        let x = self.data.site_xmat()[self.end_effector];
        Frame {
            pos: self.data.site_xpos()[self.end_effector],
            rot: [[x[0], x[1], x[2]], [x[3], x[4], x[5]], [x[6], x[7], x[8]]],
        }
    }

    /// d(end-effector position, rotation)/d(arm joints) (`mj_jacSite`): rows x, y, z of the
    /// position, then of the rotation.
    pub fn jacobian(&self) -> [[f64; ARM]; 6] {
        let nv = self.data.qvel().len();
        let (p, r) = self.data.jac_site(true, true, self.end_effector);
        let mut out = [[0.0; ARM]; 6];
        for (row, out) in out.iter_mut().enumerate() {
            let src = if row < 3 { &p } else { &r };
            out.copy_from_slice(&src[(row % 3) * nv..(row % 3) * nv + ARM]);
        }
        out
    }

    /// A site's position (`light_site`, `kettle_site`, ...).
    pub fn site(&self, name: &str) -> Result<[f64; 3]> {
        Ok(self.data.site_xpos()[site_id(&self.data, name)?])
    }

    /// A joint's anchor, the point its axis goes through.
    pub fn joint_anchor(&self, name: &str) -> Result<[f64; 3]> {
        let id = self
            .data
            .model()
            .name_to_id(MjtObjBase::mjOBJ_JOINT, name)
            .ok_or_else(|| missing("joint", name))?;
        Ok(self.data.xanchor()[id])
    }

    /// The arm joints' limits.
    pub fn arm_range(&self) -> [[f64; 2]; ARM] {
        let r = self.data.model().jnt_range();
        std::array::from_fn(|j| r[j])
    }
}

fn site_id(data: &MjData<Arc<MjModel>>, name: &str) -> Result<usize> {
    data.model()
        .name_to_id(MjtObjBase::mjOBJ_SITE, name)
        .ok_or_else(|| missing("site", name))
}

fn missing(kind: &str, name: &str) -> EnvError {
    EnvError::Unsupported {
        env: NAME.into(),
        what: format!("the scene has no {kind} {name:?}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinematics_read_the_scene_without_moving_the_env() {
        let env = Kitchen::new(KitchenOptions::default()).unwrap();
        let mut k = env.kinematics().unwrap();
        let start = k.end_effector();
        // gymnasium-robotics' initial pose puts the fingertips here (read with mujoco 3.17).
        for (a, b) in start.pos.iter().zip([-0.432, 0.119, 2.025]) {
            assert!((a - b).abs() < 1e-3, "{:?}", start.pos);
        }
        // The Jacobian predicts a small joint move's effect on the end effector.
        let (j, dq) = (k.jacobian(), [0.01, -0.02, 0.015, 0.01, -0.01, 0.02, 0.01]);
        let mut q = env.qpos();
        for (q, d) in q.iter_mut().zip(dq) {
            *q += d;
        }
        k.set(&q);
        let moved = k.end_effector().pos;
        for axis in 0..3 {
            let predicted: f64 = (0..ARM).map(|c| j[axis][c] * dq[c]).sum();
            let got = moved[axis] - start.pos[axis];
            assert!(
                (predicted - got).abs() < 2e-3,
                "axis {axis}: {predicted} vs {got}"
            );
        }
        assert_eq!(env.qpos()[..ARM], INIT_QPOS[..ARM]);
        assert!(k.site("kettle_site").is_ok() && k.joint_anchor("microwave").is_ok());
        let err = k.site("sink").unwrap_err().to_string();
        assert!(err.contains("no site \"sink\""), "{err}");
        assert!(k.arm_range()[3][1] < 0.0);
    }

    #[test]
    fn an_unknown_task_is_refused_by_name() {
        let opts = KitchenOptions {
            tasks_to_complete: vec!["microwave".into(), "dishes".into()],
            ..KitchenOptions::default()
        };
        let err = Kitchen::new(opts).err().expect("refused").to_string();
        assert!(
            err.contains("\"dishes\"") && err.contains("\"kettle\""),
            "{err}"
        );
    }
}
