//! The evaluation protocol every front end shares (`pdt eval`, `pdt finetune --eval-episodes`,
//! the Python package): what a user asks for ([`EvalRequest`]), resolved against the
//! checkpoint; the per-epoch evaluation of fine-tuning ([`EpochEval`]); and the score the paper
//! reports, the mean over the last five epochs (4.1.2, [`last_five`]).

use std::path::Path;
use std::str::FromStr;

use pdt_train::{Checkpoint, Observer, RunOptions, StepMetrics, TrainConfig};

use crate::env::EnvName;
use crate::error::{EvalError, Result};
use crate::rollout::{EvalOptions, EvalSummary, Evaluation, Mode, Policy};

/// How `R_t` is chosen, as asked for; [`EvalRequest::resolve`] turns it into a [`Mode`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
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

/// What a user asks of an evaluation; what is left unset follows the checkpoint.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalRequest {
    /// `hopper`, `Hopper-v5`, `maze2d-umaze`, ... (default: the checkpoint's dataset env, v4).
    pub env: Option<String>,
    /// Default: PDT when the checkpoint has a trained RTG head, else DT.
    pub mode: Option<ModeChoice>,
    /// DT's target (default: the best trajectory return of the fine-tuning data).
    pub target_return: Option<f64>,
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
            episodes: 10,
        }
    }
}

impl EvalRequest {
    /// The env and mode for `policy`.
    pub fn resolve(&self, policy: &Policy) -> Result<(EnvName, Mode)> {
        let env = EnvName::parse(self.env.as_deref().unwrap_or(policy.env.name()))?;
        let mode = match self.mode {
            None => match self.target_return {
                Some(target) => Mode::Dt { target },
                None => policy.default_mode(self.rtg_samples),
            },
            Some(ModeChoice::Pdt) => Mode::Pdt {
                samples: self.rtg_samples,
            },
            Some(ModeChoice::Dt) => match self.target_return.or(policy.best_return) {
                Some(target) => Mode::Dt { target },
                None => {
                    return Err(EvalError::Request(
                        "dt mode needs a target return (the checkpoint does not know its data's \
                         best return)"
                            .into(),
                    ));
                }
            },
        };
        Ok((env, mode))
    }

    /// Evaluates `policy` (loaded from `path`) and scores it. `progress(step, live)` runs before
    /// every step; returning false stops the evaluation with [`EvalError::Interrupted`].
    pub fn run(
        &self,
        policy: &Policy,
        seed: u64,
        record: bool,
        path: &Path,
        progress: &dyn Fn(usize, usize) -> bool,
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
        };
        let ev = policy.evaluate_with(&opts, path, progress)?;
        Ok((ev.summary(env.id, policy.best_return, mode), ev))
    }
}

/// Fine-tuning's observer under the paper's protocol: it passes steps on to `inner` (a progress
/// bar) and evaluates each epoch's weights in MuJoCo.
pub struct EpochEval<'a> {
    pub inner: &'a dyn Observer,
    pub request: &'a EvalRequest,
    /// The run's checkpoint path, for error messages.
    pub out: &'a Path,
    /// The run's seed; epoch `e` evaluates with seed `1000 seed + e`.
    pub seed: u64,
    /// Receives one line per epoch (the CLI prints it above its bar).
    pub report: &'a dyn Fn(&str),
    /// As [`EvalRequest::run`]'s.
    pub progress: &'a dyn Fn(usize, usize) -> bool,
}

impl Observer for EpochEval<'_> {
    fn start(&self, done: u64, total: u64) {
        self.inner.start(done, total);
    }

    fn step(&self, m: &StepMetrics) {
        self.inner.step(m);
    }

    fn cancelled(&self) -> bool {
        self.inner.cancelled()
    }

    fn epoch(
        &self,
        epoch: u64,
        snapshot: &Checkpoint,
    ) -> std::result::Result<Option<serde_json::Value>, String> {
        let policy = Policy::from_checkpoint(snapshot, self.out).map_err(|e| e.to_string())?;
        let seed = self.seed.wrapping_mul(1000).wrapping_add(epoch);
        let (summary, _) = self
            .request
            .run(&policy, seed, false, self.out, self.progress)
            .map_err(|e| e.to_string())?;
        (self.report)(&format!(
            "epoch {epoch}: return {:.1} +- {:.1}, D4RL-normalized {:.1}",
            summary.return_mean, summary.return_std, summary.d4rl_normalized_mean
        ));
        let mut v = serde_json::to_value(&summary).map_err(|e| e.to_string())?;
        v["epoch"] = epoch.into();
        Ok(Some(v))
    }
}

/// What `pdt eval --json` prints and `pdt.evaluate` returns: the summary, the checkpoint, the
/// seed and the recording, if any.
pub fn eval_json(
    summary: &EvalSummary,
    checkpoint: &Path,
    seed: u64,
    record: Option<&Path>,
) -> serde_json::Value {
    let mut v = serde_json::to_value(summary).unwrap_or_default();
    v["checkpoint"] = checkpoint.display().to_string().into();
    v["seed"] = seed.into();
    if let Some(p) = record {
        v["record"] = p.display().to_string().into();
    }
    v
}

/// What `pdt finetune --json` prints and `pdt.finetune` returns: the run's summary, with the
/// protocol's `score` ([`last_five`]) when epochs were evaluated.
pub fn train_json(summary: &pdt_train::Summary) -> serde_json::Value {
    let mut v = serde_json::to_value(summary).unwrap_or_default();
    v["action_loss_grew"] = summary.action_loss_grew().into();
    v["action_loss_warning"] = summary.action_loss_warning().into();
    if let Some(score) = last_five(&summary.epochs) {
        v["score"] = score;
    }
    v
}

/// Fits the paper's protocol into a fine-tuning run: `epochs` = (E, N) makes the run E x N
/// steps (refusing an explicit `steps` that disagrees), and `eval_episodes` > 0 evaluates after
/// every epoch (after the whole run when no epochs are given).
pub fn plan_epochs(
    cfg: &mut TrainConfig,
    opts: &mut RunOptions,
    eval_episodes: usize,
    epochs: Option<(u64, u64)>,
    steps: Option<u64>,
) -> Result<()> {
    if let Some((e, n)) = epochs {
        if e == 0 || n == 0 {
            return Err(EvalError::Request(
                "epochs and steps per epoch must be at least 1".into(),
            ));
        }
        if steps.is_some_and(|s| s != e * n) {
            return Err(EvalError::Request(format!(
                "steps disagrees with epochs x steps per epoch ({e} x {n})"
            )));
        }
        cfg.train.steps = e * n;
    }
    if eval_episodes > 0 {
        opts.epoch_steps = Some(epochs.map_or(cfg.train.steps, |(_, n)| n));
    }
    Ok(())
}

/// The paper's reported score: the means over the last five epochs' evaluations (fewer when
/// the run had fewer), or `None` without any.
pub fn last_five(epochs: &[serde_json::Value]) -> Option<serde_json::Value> {
    let tail = &epochs[epochs.len().saturating_sub(5)..];
    if tail.is_empty() {
        return None;
    }
    let mean = |key: &str| -> Option<f64> {
        let v: Vec<f64> = tail.iter().filter_map(|e| e[key].as_f64()).collect();
        (v.len() == tail.len()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    Some(serde_json::json!({
        "epochs_averaged": tail.len(),
        "return_mean": mean("return_mean"),
        "d4rl_normalized_mean": mean("d4rl_normalized_mean"),
        "dataset_normalized_mean": mean("dataset_normalized_mean"),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_score_averages_the_last_five_epochs() {
        let epochs: Vec<serde_json::Value> = (1..=7)
            .map(|e| {
                serde_json::json!({"return_mean": e as f64, "d4rl_normalized_mean": 10.0 * e as f64,
                               "dataset_normalized_mean": null})
            })
            .collect();
        let s = last_five(&epochs).unwrap();
        assert_eq!(s["epochs_averaged"], 5);
        assert_eq!(s["return_mean"], 5.0);
        assert_eq!(s["d4rl_normalized_mean"], 50.0);
        assert!(s["dataset_normalized_mean"].is_null());
        assert_eq!(last_five(&epochs[..2]).unwrap()["return_mean"], 1.5);
        assert!(last_five(&[]).is_none());
    }

    #[test]
    fn epochs_set_the_run_length_and_the_evaluation_interval() {
        let mut cfg = TrainConfig::default();
        let mut opts = RunOptions::new("ft.mpk");
        plan_epochs(&mut cfg, &mut opts, 10, Some((6, 500)), None).unwrap();
        assert_eq!((cfg.train.steps, opts.epoch_steps), (3000, Some(500)));
        // No epochs: one evaluation at the end of the run; no episodes: none.
        let mut opts = RunOptions::new("ft.mpk");
        cfg.train.steps = 700;
        plan_epochs(&mut cfg, &mut opts, 5, None, Some(700)).unwrap();
        assert_eq!(opts.epoch_steps, Some(700));
        let mut opts = RunOptions::new("ft.mpk");
        plan_epochs(&mut cfg, &mut opts, 0, None, None).unwrap();
        assert_eq!(opts.epoch_steps, None);
        let err = plan_epochs(&mut cfg, &mut opts, 1, Some((6, 2)), Some(7)).unwrap_err();
        assert!(err.to_string().contains("6 x 2"), "{err}");
        assert!(plan_epochs(&mut cfg, &mut opts, 1, Some((0, 2)), None).is_err());
    }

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
