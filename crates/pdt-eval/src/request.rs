//! What a user asks of an evaluation ([`EvalRequest`]: env, mode, target, episodes), resolved
//! against the policy; shared by `pdt eval`, fine-tuning's per-epoch evaluation and Python.

use std::path::Path;
use std::str::FromStr;

use pdt_data::Cancel;
use pdt_env::EnvName;
use pdt_model::DtTarget;

use crate::error::{EvalError, Result};
use crate::rollout::{EvalOptions, EvalSummary, Evaluation, Mode, Policy};

/// How `R_t` is chosen, as asked for; [`EvalRequest::resolve`] turns it into a [`Mode`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase", try_from = "String")]
pub enum ModeChoice {
    /// The largest of `rtg_samples` bins drawn from the RTG head (paper Eq. 3).
    Pdt,
    /// The target return, decremented by each reward (the Decision Transformer).
    Dt,
}

impl FromStr for ModeChoice {
    type Err = EvalError;

    fn from_str(s: &str) -> Result<Self> {
        match s {
            "pdt" => Ok(ModeChoice::Pdt),
            "dt" => Ok(ModeChoice::Dt),
            _ => Err(EvalError::Request(format!(
                "unknown mode '{s}' (pdt or dt)"
            ))),
        }
    }
}

// Read as the flag is, so that a bad name is refused in the same words everywhere.
impl TryFrom<String> for ModeChoice {
    type Error = EvalError;

    fn try_from(s: String) -> Result<Self> {
        s.parse()
    }
}

/// What `pdt eval --json` prints and `pdt.evaluate` returns: the summary, the checkpoint, the
/// seed and the recording, if any.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct EvalReport {
    #[serde(flatten)]
    pub summary: crate::EvalSummary,
    pub checkpoint: std::path::PathBuf,
    pub seed: u64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub record: Option<std::path::PathBuf>,
}

/// What a user asks of an evaluation; what is left unset follows the checkpoint.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalRequest {
    /// `hopper`, `Hopper-v5`, `maze2d-umaze`, ... (default: the checkpoint's dataset env, v4).
    pub env: Option<String>,
    /// Default: PDT when the checkpoint has a trained RTG head, else DT.
    pub mode: Option<ModeChoice>,
    /// DT's target (default: the checkpoint's `dt_target`, the labelled subset's best return
    /// unless its config says otherwise).
    pub target_return: Option<DtTarget>,
    /// PDT: bins drawn from the RTG head each step.
    pub rtg_samples: usize,
    /// Stop each episode after this many steps (default: the env's limit).
    pub max_steps: Option<usize>,
    pub episodes: usize,
}

impl Default for EvalRequest {
    fn default() -> Self {
        EvalRequest {
            env: None,
            mode: None,
            target_return: None,
            rtg_samples: crate::DEFAULT_RTG_SAMPLES,
            max_steps: None,
            episodes: crate::DEFAULT_EPISODES,
        }
    }
}

impl EvalRequest {
    /// The env and mode for `policy`.
    pub fn resolve(&self, policy: &Policy) -> Result<(EnvName, Mode)> {
        let env = EnvName::parse(self.env.as_deref().unwrap_or(policy.env.name()))?;
        let dt = |rule: DtTarget| -> Result<Mode> {
            Ok(Mode::Dt {
                target: policy.target(rule)?,
            })
        };
        let mode = match (self.mode, self.target_return) {
            (None, None) => policy.default_mode(self.rtg_samples)?,
            (None | Some(ModeChoice::Dt), Some(rule)) => dt(rule)?,
            (Some(ModeChoice::Dt), None) => dt(policy.dt_target)?,
            (Some(ModeChoice::Pdt), _) => Mode::Pdt {
                samples: self.rtg_samples,
            },
        };
        Ok((env, mode))
    }

    /// Evaluates `policy` (loaded from `path`) and scores it. `progress(step, live)` runs before
    /// every step; `cancel` stops the evaluation with [`EvalError::Interrupted`].
    pub fn run(
        &self,
        policy: &Policy,
        seed: u64,
        record: bool,
        path: &Path,
        progress: &dyn Fn(usize, usize),
        cancel: &Cancel,
    ) -> Result<(EvalSummary, Evaluation)> {
        if self.episodes == 0 {
            return Err(EvalError::Request("episodes must be at least 1".into()));
        }
        let (env, mode) = self.resolve(policy)?;
        let opts = EvalOptions {
            env,
            episodes: self.episodes,
            seed,
            mode,
            max_steps: self.max_steps,
            record,
            cancel: cancel.clone(),
        };
        let ev = policy.evaluate_with(&opts, path, progress)?;
        let mut summary = ev.summary(env.id, policy.best_return, mode);
        if !policy.reads_returns() {
            summary.target_return = None;
        }
        Ok((summary, ev))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn modes_parse_by_name() {
        assert_eq!("dt".parse::<ModeChoice>().unwrap(), ModeChoice::Dt);
        assert!(
            "ppo"
                .parse::<ModeChoice>()
                .unwrap_err()
                .to_string()
                .contains("pdt or dt")
        );
    }
}
