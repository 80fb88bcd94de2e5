//! The MuJoCo side of every env: loading a model, the crate's one `unsafe` (MuJoCo's log
//! handler, at the FFI boundary), and [`Sim`], the physics state and bookkeeping that locomotion
//! and maze2d step alike. It sits below both env modules, so neither needs the other.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Once};

use mujoco_rs::prelude::*;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::error::{EnvError, Result};

/// MuJoCo prints warnings to stdout and writes MUJOCO_LOG.TXT by default. pdt reads the warning
/// counters instead (and fails the episode), and turns a fatal error into one stderr line.
fn quiet_mujoco() {
    static ONCE: Once = Once::new();
    fn handler(message: &MjLogMessage) {
        if message.level() == MjtLogLevel::mjLOG_ERROR {
            eprintln!("error: MuJoCo: {}", message.subject());
        }
    }
    ONCE.call_once(|| {
        // SAFETY: `Once` runs this before the first model load of the process; pdt loads models
        // only through `load_model`, which calls this first, so no other thread is inside
        // MuJoCo while the handler is installed.
        unsafe { mujoco_rs::logging::set_log_handler(handler) };
    });
}

pub(crate) fn load_model(path: &Path) -> Result<Arc<MjModel>> {
    quiet_mujoco();
    MjModel::from_xml(path)
        .map(Arc::new)
        .map_err(|e| EnvError::Model {
            path: path.to_path_buf(),
            detail: e.to_string(),
        })
}

pub(crate) fn load_model_str(name: &str, xml: &str) -> Result<Arc<MjModel>> {
    quiet_mujoco();
    MjModel::from_xml_string(xml)
        .map(Arc::new)
        .map_err(|e| EnvError::Model {
            path: PathBuf::from(name),
            detail: e.to_string(),
        })
}

/// Simulation state shared by every env: MuJoCo data, reset noise, the step counter and the
/// warning counters seen so far.
pub(crate) struct Sim {
    pub data: MjData<Arc<MjModel>>,
    pub init_qpos: Vec<f64>,
    pub init_qvel: Vec<f64>,
    pub rng: ChaCha8Rng,
    pub elapsed: usize,
    pub done: bool,
    /// The steps after which the env truncates an episode itself (gymnasium's `TimeLimit`);
    /// `None` when a wrapper does it (`gymnasium.make` of pdt's registered envs).
    pub time_limit: Option<usize>,
    warnings: Vec<i32>,
}

/// The warnings that mean the physics blew up (MuJoCo resets the state when they fire).
const INSTABILITY: [(MjtWarning, &str); 3] = [
    (MjtWarning::mjWARN_BADQACC, "NaN, Inf or huge value in qacc"),
    (MjtWarning::mjWARN_BADQVEL, "NaN, Inf or huge value in qvel"),
    (MjtWarning::mjWARN_BADQPOS, "NaN, Inf or huge value in qpos"),
];

impl Sim {
    /// A simulation whose episodes are truncated after `max_steps` steps.
    pub fn new(model: Arc<MjModel>, max_steps: usize) -> Sim {
        let data = MjData::new(model);
        let init_qpos = data.qpos().to_vec();
        let init_qvel = data.qvel().to_vec();
        let warnings = Self::counts(&data);
        Sim {
            data,
            init_qpos,
            init_qvel,
            rng: ChaCha8Rng::seed_from_u64(0),
            elapsed: 0,
            done: false,
            time_limit: Some(max_steps),
            warnings,
        }
    }

    fn counts(data: &MjData<Arc<MjModel>>) -> Vec<i32> {
        INSTABILITY
            .iter()
            .map(|(w, _)| data.warning()[*w as usize].number)
            .collect()
    }

    pub fn nq(&self) -> usize {
        self.data.qpos().len()
    }

    pub fn nv(&self) -> usize {
        self.data.qvel().len()
    }

    pub fn timestep(&self) -> f64 {
        self.data.model().ffi().opt.timestep
    }

    /// The actuators' control ranges: gymnasium's action space.
    pub fn ctrl_range(&self) -> (Vec<f64>, Vec<f64>) {
        self.data
            .model()
            .actuator_ctrlrange()
            .iter()
            .map(|r| (r[0], r[1]))
            .unzip()
    }

    /// gymnasium's `reset`: `mj_resetData`, a new episode, optionally a new noise stream.
    pub fn begin(&mut self, seed: Option<u64>) {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        self.data.reset();
        self.warnings = Self::counts(&self.data);
        self.elapsed = 0;
        self.done = false;
    }

    pub fn uniform(&mut self, n: usize, scale: f64) -> Vec<f64> {
        (0..n)
            .map(|_| self.rng.random_range(-scale..scale))
            .collect()
    }

    pub fn normal(&mut self, n: usize, scale: f64) -> Vec<f64> {
        (0..n)
            .map(|_| {
                let z: f64 = self.rng.sample(StandardNormal);
                scale * z
            })
            .collect()
    }

    /// gymnasium's `set_state`: copy, then `mj_forward`.
    pub fn set_state(&mut self, env: &str, qpos: &[f64], qvel: &[f64]) -> Result<()> {
        let (nq, nv) = (self.nq(), self.nv());
        if qpos.len() != nq || qvel.len() != nv {
            return Err(EnvError::StateLength {
                env: env.into(),
                got_q: qpos.len(),
                got_v: qvel.len(),
                nq,
                nv,
            });
        }
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        // A new state is a new chance to step, even after the episode ended.
        self.done = false;
        Ok(())
    }

    /// Checks an action before it reaches MuJoCo.
    pub fn check_action(&self, env: &str, action: &[f32]) -> Result<()> {
        if self.done {
            return Err(EnvError::EpisodeOver { env: env.into() });
        }
        let want = self.data.ctrl().len();
        if action.len() != want {
            return Err(EnvError::ActionLength {
                env: env.into(),
                got: action.len(),
                want,
            });
        }
        if let Some((index, &value)) = action.iter().enumerate().find(|(_, a)| !a.is_finite()) {
            return Err(EnvError::NonFiniteAction {
                env: env.into(),
                index,
                value,
            });
        }
        Ok(())
    }

    /// `ctrl = action`, `frame_skip` x `mj_step`, then `mj_rnePostConstraint` (gymnasium's
    /// `_step_mujoco_simulation`), failing the episode if MuJoCo flagged instability.
    pub fn simulate(
        &mut self,
        env: &str,
        action: &[f32],
        frame_skip: usize,
        rne: bool,
    ) -> Result<()> {
        let ctrl: Vec<f64> = action.iter().map(|&a| f64::from(a)).collect();
        self.simulate_ctrl(env, &ctrl, frame_skip, rne)
    }

    /// [`Sim::simulate`] with the controls already made (kitchen's position targets).
    pub fn simulate_ctrl(
        &mut self,
        env: &str,
        ctrl: &[f64],
        frame_skip: usize,
        rne: bool,
    ) -> Result<()> {
        self.data.ctrl_mut().copy_from_slice(ctrl);
        for _ in 0..frame_skip {
            self.data.step();
        }
        if rne {
            self.data.rne_post_constraint();
        }
        self.elapsed += 1;
        let now = Self::counts(&self.data);
        if let Some(i) = (0..now.len()).find(|&i| now[i] > self.warnings[i]) {
            self.done = true;
            return Err(EnvError::Unstable {
                env: env.into(),
                warning: INSTABILITY[i].1.into(),
                step: self.elapsed,
            });
        }
        Ok(())
    }

    /// gymnasium's `TimeLimit` (where the env keeps one), and no more steps once an episode
    /// ended.
    pub fn finish(&mut self, terminated: bool) -> bool {
        let truncated = self.time_limit.is_some_and(|n| self.elapsed >= n);
        self.done = terminated || truncated;
        truncated
    }
}
