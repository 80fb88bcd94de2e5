//! The paper's fine-tuning protocol (4.1.2): the per-epoch evaluation of every scored run
//! ([`EpochEval`]), the score the paper reports, the mean over the last five epochs
//! ([`Score`]), and the run length epochs make ([`plan_epochs`]).

use std::path::Path;

use pdt_data::Cancel;
use pdt_eval::{EvalRequest, EvalSummary, Policy};
use pdt_train::{EpochError, Observer, RunOptions, Snapshot, TrainConfig};
use serde::{Deserialize, Serialize};

use crate::error::JobError;

/// Most evaluation episodes per epoch, and most epochs, that [`epoch_seed`] keeps apart.
pub const MAX_EPOCH_EPISODES: u64 = 1 << 16;

/// The reset seed of the first evaluation episode of `epoch` in a run seeded `seed`; episode
/// `i` resets with this + `i` (as `pdt eval --seed` does). The run seed fills the high 32 bits,
/// the epoch the next 16 and the episode the low 16, so every episode of a run starts from its
/// own seed, distinct across epochs and across run seeds (below 2^32), while the methods of one
/// run seed see the same starts, which makes their comparison paired.
pub fn epoch_seed(seed: u64, epoch: u64) -> u64 {
    (seed << 32) | ((epoch % MAX_EPOCH_EPISODES) << 16)
}

/// One epoch's evaluation, as `metrics.jsonl` and the summaries hold it.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpochScore {
    pub epoch: u64,
    #[serde(flatten)]
    pub eval: EvalSummary,
}

/// The paper's reported score: the means over the last five epochs' evaluations (fewer when
/// the run had fewer).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Score {
    pub epochs_averaged: usize,
    pub return_mean: f64,
    pub d4rl_normalized_mean: f64,
    /// `null` when the checkpoint does not know its data's best return.
    pub dataset_normalized_mean: Option<f64>,
}

impl Score {
    /// `None` without any evaluated epoch.
    pub fn last_five(epochs: &[EpochScore]) -> Option<Score> {
        let tail = &epochs[epochs.len().saturating_sub(5)..];
        if tail.is_empty() {
            return None;
        }
        let n = tail.len() as f64;
        let mean =
            |f: &dyn Fn(&EvalSummary) -> f64| tail.iter().map(|e| f(&e.eval)).sum::<f64>() / n;
        let dataset: Option<Vec<f64>> = tail
            .iter()
            .map(|e| e.eval.dataset_normalized_mean)
            .collect();
        Some(Score {
            epochs_averaged: tail.len(),
            return_mean: mean(&|e| e.return_mean),
            d4rl_normalized_mean: mean(&|e| e.d4rl_normalized_mean),
            dataset_normalized_mean: dataset.map(|v| v.iter().sum::<f64>() / n),
        })
    }
}

/// A training run's observer under the paper's protocol: it passes steps on to `inner` (a
/// progress bar) and evaluates each epoch's weights in MuJoCo. It observes every trainer's runs
/// (fine-tuning, DT and BC; CQL and CQL+BC) alike.
pub struct EpochEval<'a, O: ?Sized = dyn Observer<EpochScore>> {
    pub inner: &'a O,
    pub request: &'a EvalRequest,
    /// The run's checkpoint path, for error messages.
    pub out: &'a Path,
    /// The run's seed; epoch `e` evaluates from [`epoch_seed`]`(seed, e)`.
    pub seed: u64,
    /// Receives one line per epoch (a front end prints it above its bar).
    pub report: &'a dyn Fn(&str),
}

impl<O: Observer<EpochScore> + ?Sized> Observer<EpochScore> for EpochEval<'_, O> {
    fn start(&self, done: u64, total: u64) {
        self.inner.start(done, total);
    }

    fn step(&self, step: u64, line: &dyn std::fmt::Display) {
        self.inner.step(step, line);
    }

    fn epoch(
        &self,
        epoch: u64,
        snapshot: &Snapshot,
        cancel: &Cancel,
    ) -> Result<Option<EpochScore>, EpochError> {
        let policy = Policy::from_artifact(&snapshot.artifact, self.out)?;
        let seed = epoch_seed(self.seed, epoch);
        let (eval, _) = self
            .request
            .run(&policy, seed, false, self.out, &|_, _| (), cancel)?;
        (self.report)(&format!(
            "epoch {epoch}: return {:.1} +- {:.1}, D4RL-normalized {:.1}",
            eval.return_mean, eval.return_std, eval.d4rl_normalized_mean
        ));
        Ok(Some(EpochScore { epoch, eval }))
    }
}

/// The protocol's score of a run's epochs, where they were evaluated.
pub fn score_of<E: AsEpoch>(epochs: &[E]) -> Option<Score> {
    let scored: Vec<EpochScore> = epochs.iter().filter_map(AsEpoch::score).cloned().collect();
    Score::last_five(&scored)
}

/// An epoch result that may carry an evaluation: runs without the protocol (`()`) carry none.
pub trait AsEpoch {
    fn score(&self) -> Option<&EpochScore>;
}

impl AsEpoch for () {
    fn score(&self) -> Option<&EpochScore> {
        None
    }
}

impl AsEpoch for EpochScore {
    fn score(&self) -> Option<&EpochScore> {
        Some(self)
    }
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
) -> Result<(), JobError> {
    plan_steps(&mut cfg.train.steps, opts, eval_episodes, epochs, steps)
}

/// [`plan_epochs`] for any run's length `run_steps` (CQL's `train.steps`).
pub fn plan_steps(
    run_steps: &mut u64,
    opts: &mut RunOptions,
    eval_episodes: usize,
    epochs: Option<(u64, u64)>,
    steps: Option<u64>,
) -> Result<(), JobError> {
    let bad = |why: String| Err(JobError::Protocol(why));
    if eval_episodes as u64 > MAX_EPOCH_EPISODES {
        return bad(format!(
            "at most {MAX_EPOCH_EPISODES} evaluation episodes per epoch (each starts from its own seed)"
        ));
    }
    if let Some((e, n)) = epochs {
        if e == 0 || n == 0 {
            return bad("epochs and steps per epoch must be at least 1".into());
        }
        if e >= MAX_EPOCH_EPISODES {
            return bad(format!(
                "at most {} epochs (each evaluates from its own seeds)",
                MAX_EPOCH_EPISODES - 1
            ));
        }
        if steps.is_some_and(|s| s != e * n) {
            return bad(format!(
                "steps disagrees with epochs x steps per epoch ({e} x {n})"
            ));
        }
        *run_steps = e * n;
    }
    if eval_episodes > 0 {
        opts.epoch_steps = Some(epochs.map_or(*run_steps, |(_, n)| n));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn epoch(e: u64, ret: f64, dataset: Option<f64>) -> EpochScore {
        EpochScore {
            epoch: e,
            eval: EvalSummary {
                env: "Hopper-v4".into(),
                mode: "dt".into(),
                episodes: Vec::new(),
                return_mean: ret,
                return_std: 0.0,
                length_mean: 0.0,
                d4rl_normalized_mean: 10.0 * ret,
                dataset_normalized_mean: dataset,
                target_return: None,
                failures: 0,
                env_steps: 0,
                env_steps_per_s: 0.0,
                task_rates: None,
            },
        }
    }

    #[test]
    fn the_score_averages_the_last_five_epochs() {
        let epochs: Vec<EpochScore> = (1..=7).map(|e| epoch(e, e as f64, None)).collect();
        let s = Score::last_five(&epochs).unwrap();
        assert_eq!(s.epochs_averaged, 5);
        assert_eq!(s.return_mean, 5.0);
        assert_eq!(s.d4rl_normalized_mean, 50.0);
        assert!(s.dataset_normalized_mean.is_none());
        assert_eq!(Score::last_five(&epochs[..2]).unwrap().return_mean, 1.5);
        assert!(Score::last_five(&[]).is_none());
        let known: Vec<EpochScore> = (1..=2).map(|e| epoch(e, 1.0, Some(e as f64))).collect();
        assert_eq!(
            Score::last_five(&known).unwrap().dataset_normalized_mean,
            Some(1.5)
        );
        // The JSON keeps the flat shape every reader knows.
        let v = serde_json::to_value(&epochs[0]).unwrap();
        assert_eq!(
            (v["epoch"].as_u64(), v["return_mean"].as_f64()),
            (Some(1), Some(1.0))
        );
    }

    #[test]
    fn every_evaluation_episode_of_a_run_starts_from_its_own_seed() {
        // The protocol's grid: 3 run seeds x 10 epochs x 10 episodes, each one reset seed.
        let mut starts = std::collections::BTreeSet::new();
        for seed in 0..3 {
            for epoch in 1..=10 {
                for i in 0..10 {
                    assert!(starts.insert(epoch_seed(seed, epoch) + i));
                }
            }
        }
        assert_eq!(starts.len(), 300);
        // The largest epoch and episode counts allowed stay apart too.
        let last = epoch_seed(0, MAX_EPOCH_EPISODES - 1) + MAX_EPOCH_EPISODES - 1;
        assert!(last < epoch_seed(1, 1));
        let mut cfg = TrainConfig::default();
        let mut opts = RunOptions::new("ft.mpk");
        let many = MAX_EPOCH_EPISODES as usize + 1;
        assert!(plan_epochs(&mut cfg, &mut opts, many, Some((10, 5)), None).is_err());
        let epochs = Some((MAX_EPOCH_EPISODES, 1));
        assert!(plan_epochs(&mut cfg, &mut opts, 10, epochs, None).is_err());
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
}
