use std::path::PathBuf;

/// Everything an environment can fail at, each with what and where.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error(
        "robot XMLs not found ({looked}): install gymnasium==1.4.0 (`just setup`; in Python \
         `pip install 'pdt-py[gym]'`), or set PDT_ASSETS to its gymnasium/envs/mujoco/assets \
         directory"
    )]
    AssetsMissing { looked: String },
    #[error("{path}: MuJoCo could not load the model: {detail}")]
    Model { path: PathBuf, detail: String },
    #[error("unknown env '{name}' (known: {known})")]
    UnknownEnv { name: String, known: String },
    #[error("{env}: {what}")]
    Unsupported { env: String, what: String },
    #[error("{env}: action has {got} values, the env takes {want}")]
    ActionLength {
        env: String,
        got: usize,
        want: usize,
    },
    #[error("{env}: action {index} is {value} (a diverged model?)")]
    NonFiniteAction {
        env: String,
        index: usize,
        value: f32,
    },
    #[error("{env}: qpos has {got_q} values and qvel {got_v}; the model has nq {nq}, nv {nv}")]
    StateLength {
        env: String,
        got_q: usize,
        got_v: usize,
        nq: usize,
        nv: usize,
    },
    #[error("{env}: MuJoCo reports the simulation unstable ({warning}) at step {step}")]
    Unstable {
        env: String,
        warning: String,
        step: usize,
    },
    #[error("{env}: step() after the episode ended (reset first)")]
    EpisodeOver { env: String },
}

pub type Result<T> = std::result::Result<T, EnvError>;
