//! `pdt collect`: D4RL-style datasets from real MuJoCo rollouts (SPEC.md §6).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Result, bail};
use clap::Args;
use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
use pdt_collect::ars::ArsRun;
use pdt_collect::{Behaviour, CollectRequest, Quality, default_cache_dir};
use pdt_env::EnvName;

use crate::flags::size_pool;
use crate::out;

/// `--quality`: [`Quality`]'s names, listed in `--help` and in the error for any other.
fn quality_parser() -> impl TypedValueParser<Value = Quality> {
    PossibleValuesParser::new(pdt_model::names::<Quality>()).try_map(|s| s.parse::<Quality>())
}

/// `--behaviour`: [`Behaviour`]'s names, each with what it costs in `--help`.
fn behaviour_parser() -> impl TypedValueParser<Value = Behaviour> {
    let help = |b: Behaviour| match b {
        Behaviour::Ars => "Augmented Random Search: linear policies, minutes to train",
        Behaviour::Sac => {
            "Online SAC, as D4RL made its data: hours for 1M steps on two cores; the run is kept \
             and resumes where a killed one stopped"
        }
    };
    PossibleValuesParser::new(
        [Behaviour::Ars, Behaviour::Sac].map(|b| PossibleValue::new(b.name()).help(help(b))),
    )
    .try_map(|s| s.parse::<Behaviour>())
}

#[derive(Args, Debug)]
#[command(
    after_help = "Examples:\n  pdt collect hopper --quality medium-replay -o hopper-medium-replay-v2.hdf5\n  \
pdt collect halfcheetah --behaviour sac --quality expert -o halfcheetah-expert-v2.hdf5\n  \
pdt collect maze2d-umaze --steps 100k -o maze2d-umaze-v1.hdf5\n  \
pdt collect kitchen --quality partial --episodes 600 -o kitchen-partial.hdf5"
)]
pub struct CollectArgs {
    /// hopper, halfcheetah, walker2d (gymnasium v4, or -v5), maze2d-umaze|medium|large,
    /// kitchen (FrankaKitchen-v1).
    pub env: String,
    /// The behaviour policy (locomotion, default medium; maze2d always uses the waypoint
    /// controller). Kitchen's scripted controller: `complete` does microwave, kettle, light
    /// switch, slide cabinet in that order; `mixed` four of its seven tasks, never those in
    /// order; `partial` (the default) a third complete, the rest mixed.
    #[arg(long, value_parser = quality_parser())]
    pub quality: Option<Quality>,
    /// The algorithm that trains the medium and expert policies (locomotion).
    #[arg(long, value_parser = behaviour_parser(), default_value = "ars")]
    pub behaviour: Behaviour,
    /// SAC's env-step budget (default 1M, D4RL's). The run lives in the policy cache's `sac/`
    /// directory: a longer budget later continues it.
    #[arg(long, value_parser = pdt_train::parse_steps)]
    pub sac_steps: Option<u64>,
    /// Episodes to record (locomotion and kitchen; default 100; medium-replay keeps every
    /// training rollout unless set, else spreads this many over training).
    #[arg(long, conflicts_with = "transitions")]
    pub episodes: Option<usize>,
    /// Record exactly this many transitions, the last episode cut and marked a time limit
    /// (D4RL's medium and expert: 1M, medium-expert 2M); medium-replay keeps its first ones.
    #[arg(long, value_parser = pdt_train::parse_steps)]
    pub transitions: Option<u64>,
    /// SAC: record these policies (written by --save-policies) instead of training; medium-replay
    /// still retrains the run up to their medium policy.
    #[arg(long)]
    pub policies: Option<PathBuf>,
    /// SAC: write the medium and expert policies recorded here to this file (about 0.7 MB).
    #[arg(long)]
    pub save_policies: Option<PathBuf>,
    /// Transitions to record (maze2d's single stream; default 100k).
    #[arg(long, value_parser = pdt_train::parse_steps)]
    pub steps: Option<u64>,
    /// Seed of the policy training, the resets and the noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Gaussian noise added to ARS's medium and expert actions (D4RL's policies are
    /// stochastic; SAC's are sampled from the policy itself) and to kitchen's free moves (a
    /// third of it in contact).
    #[arg(long, default_value_t = 0.1)]
    pub action_noise: f64,
    /// Kitchen: the rewards recorded. `ordered` (the default, the paper's): +1 when the next
    /// of microwave, kettle, light switch, slide cabinet completes; `once` (D4RL's): +1 the
    /// first time each completes; `count` (Minari's): how many are complete at each step.
    #[arg(long, value_name = "ordered|once|count")]
    pub kitchen_reward: Option<pdt_data::kitchen::KitchenReward>,
    /// ARS's environment-step budget (default per robot: hopper 2M, others 3M).
    #[arg(long, value_parser = pdt_train::parse_steps)]
    pub budget_steps: Option<u64>,
    /// Where trained ARS policies are cached, SAC runs in its `sac/` (default:
    /// $XDG_CACHE_HOME/pdt/ars or ~/.cache/pdt/ars).
    #[arg(long)]
    pub policy_cache: Option<PathBuf>,
    /// Compute threads (default: every core). The data does not depend on it.
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// The D4RL HDF5 file to write.
    #[arg(short, long)]
    pub out: PathBuf,
    /// Replace an existing output.
    #[arg(long)]
    pub force: bool,
    /// Print one JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

/// The ARS or SAC bar (made only when one trains) and the line after training.
pub(crate) struct CollectBar {
    bar: std::sync::OnceLock<pdt_progress::TrainBar>,
    /// Recording the dataset's transitions.
    record: std::sync::OnceLock<pdt_progress::TrainBar>,
    quiet: bool,
}

impl CollectBar {
    pub(crate) fn new(quiet: bool) -> Self {
        CollectBar {
            bar: std::sync::OnceLock::new(),
            record: std::sync::OnceLock::new(),
            quiet,
        }
    }
}

impl pdt_collect::CollectObserver for CollectBar {
    fn ars_start(&self, budget_steps: u64) {
        let bar = self.bar.get_or_init(|| pdt_progress::TrainBar::new("ars"));
        pdt_train::Observer::<()>::start(bar, 0, budget_steps);
    }

    fn ars_progress(&self, iteration: usize, env_steps: u64, best: f64) {
        if let Some(bar) = self.bar.get() {
            bar.set(
                env_steps,
                &format!("iteration {iteration}, best eval return {best:.0}"),
            );
        }
    }

    fn ars_trained(&self, run: &ArsRun, cached: &std::path::Path) {
        if self.quiet {
            return;
        }
        let line = format!(
            "trained ARS on {} in {:.0} s ({} env steps): expert {:.1}, medium {:.1}; cached in {}",
            run.env,
            run.seconds,
            run.env_steps,
            run.expert().eval_return,
            run.medium().eval_return,
            cached.display()
        );
        match self.bar.get() {
            Some(bar) => bar.println(&line),
            None => eprintln!("{line}"),
        }
    }

    fn sac_start(&self, dir: &std::path::Path, total_steps: u64) {
        let bar = self.bar.get_or_init(|| pdt_progress::TrainBar::new("sac"));
        pdt_train::Observer::<()>::start(bar, 0, total_steps);
        if !self.quiet {
            bar.println(&format!("SAC run in {}", dir.display()));
        }
    }

    fn sac_progress(&self, p: &pdt_collect::sac::SacProgress) {
        if let Some(bar) = self.bar.get() {
            let eval = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.0}"));
            bar.set(
                p.env_steps,
                &format!(
                    "episode {}, eval return {} (best {})",
                    p.episodes,
                    eval(p.last_eval),
                    eval(p.best_eval)
                ),
            );
        }
    }

    fn record_start(&self, total: u64) {
        let bar = self
            .record
            .get_or_init(|| pdt_progress::TrainBar::new("record"));
        pdt_train::Observer::<()>::start(bar, 0, total);
    }

    fn recorded(&self, done: u64) {
        if let Some(bar) = self.record.get() {
            bar.set(done, "transitions");
        }
    }

    fn sac_trained(&self, run: &pdt_collect::sac::SacRun, dir: &std::path::Path) {
        if self.quiet {
            return;
        }
        let ret = |s: Option<&pdt_collect::sac::SacSnapshot>| s.map_or(f64::NAN, |s| s.eval_return);
        let line = format!(
            "SAC on {}: {} env steps in {:.0} s; expert {:.1}; run in {}",
            run.env,
            run.env_steps,
            run.seconds,
            ret(run.expert()),
            dir.display()
        );
        match self.bar.get() {
            Some(bar) => bar.println(&line),
            None => eprintln!("{line}"),
        }
    }
}

pub fn collect(args: CollectArgs) -> Result<()> {
    let started = Instant::now();
    size_pool(args.threads)?;
    match (args.behaviour, args.budget_steps, args.sac_steps) {
        (Behaviour::Sac, Some(_), _) => {
            bail!("--budget-steps is ARS's budget; SAC's is --sac-steps")
        }
        (Behaviour::Ars, _, Some(_)) => {
            bail!("--sac-steps needs --behaviour sac (ARS's budget is --budget-steps)")
        }
        _ => {}
    }
    if args.behaviour == Behaviour::Ars && (args.policies.is_some() || args.save_policies.is_some())
    {
        bail!("--policies and --save-policies are SAC's (use --behaviour sac)");
    }
    let sac_policies = args
        .policies
        .as_deref()
        .map(pdt_collect::sac::SacPolicies::read)
        .transpose()?;
    if args.out.exists() && !args.force {
        bail!("{} exists (use --force to replace it)", args.out.display());
    }
    let env = EnvName::parse(&args.env)?;
    let kitchen = env.id == pdt_data::EnvId::Kitchen;
    if args.kitchen_reward.is_some() && !kitchen {
        bail!(
            "--kitchen-reward is kitchen's ({} has its env's rewards)",
            env.display()
        );
    }
    let default_quality = if kitchen {
        Quality::Partial
    } else {
        Quality::Medium
    };
    let req = CollectRequest {
        env,
        quality: args.quality.unwrap_or(default_quality),
        behaviour: args.behaviour,
        sac_steps: args.sac_steps,
        episodes: args.episodes,
        steps: args.steps,
        transitions: args.transitions,
        sac_policies,
        seed: args.seed,
        action_noise: args.action_noise,
        kitchen_reward: args.kitchen_reward.unwrap_or_default(),
        budget_steps: args.budget_steps,
        policy_cache: args.policy_cache.clone().unwrap_or_else(default_cache_dir),
        cancel: crate::stop(),
    };
    let observer = CollectBar::new(args.json);
    let collected = pdt_collect::dataset::collect(&req, &observer)?;
    drop(observer);
    if let Some(path) = &args.save_policies {
        let Some(pdt_collect::dataset::BehaviourPolicies::Sac(p)) = &collected.policies else {
            bail!("--save-policies keeps SAC policies, and this collection has none");
        };
        p.write(path)?;
    }
    pdt_data::write_d4rl_atomic(
        &args.out,
        &collected.file,
        pdt_data::WriteOptions::default(),
        args.force,
    )?;
    let s = &collected.summary;
    let wall_time = started.elapsed().as_secs_f64();
    if args.json {
        let mut v = serde_json::to_value(s)?;
        v["out"] = args.out.display().to_string().into();
        v["wall_time"] = wall_time.into();
        return out(&serde_json::to_string_pretty(&v)?);
    }
    let mut text = format!(
        "collected {} -> {}: {} trajectories, {} transitions, return mean {:.1} (min {:.1}, max {:.1}; D4RL-normalized {:.1}) in {:.1} s",
        s.env,
        args.out.display(),
        s.trajectories,
        s.transitions,
        s.return_mean,
        s.return_min,
        s.return_max,
        s.d4rl_normalized_mean,
        wall_time
    );
    if let Some(k) = &s.kitchen {
        text.push_str(&kitchen_lines(k));
    }
    out(&text)
}

/// What the kitchen controller did: the target tasks in order, then each task's rate.
fn kitchen_lines(k: &pdt_collect::kitchen::KitchenStats) -> String {
    let mut text = format!(
        "\n  rewards: {}; the four target tasks in order: {} episodes done, {} planned",
        k.reward.name(),
        k.target_completed,
        k.target_planned
    );
    for (task, r) in &k.tasks {
        if r.planned > 0 {
            let pct = 100.0 * r.completed as f64 / r.planned as f64;
            text.push_str(&format!(
                "\n  {task:<14} {:>5} of {:>5} planned ({pct:.0}%)",
                r.completed, r.planned
            ));
        }
    }
    text
}

#[cfg(test)]
mod tests {
    use clap::{Args, Command, FromArgMatches};

    use super::*;

    fn command() -> Command {
        CollectArgs::augment_args(Command::new("collect"))
    }

    #[test]
    fn quality_and_behaviour_take_their_names_and_list_them() {
        let m = command()
            .try_get_matches_from(["collect", "hopper", "--quality", "medium-replay", "-o", "x"])
            .unwrap();
        let args = CollectArgs::from_arg_matches(&m).unwrap();
        assert_eq!(args.quality, Some(Quality::MediumReplay));
        assert_eq!(args.behaviour, Behaviour::Ars);
        let help = command().render_long_help().to_string();
        assert!(
            help.contains(
                "[possible values: random, medium, medium-replay, expert, medium-expert, \
                 complete, partial,"
            ),
            "{help}"
        );
        assert!(
            help.contains("- sac: Online SAC, as D4RL made its data"),
            "{help}"
        );
        let err = command()
            .try_get_matches_from(["collect", "hopper", "--quality", "best", "-o", "x"])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("invalid value 'best' for '--quality <QUALITY>'")
                && err.contains("[possible values: random, medium, medium-replay"),
            "{err}"
        );
    }
}
