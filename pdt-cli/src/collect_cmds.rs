//! `pdt collect`: D4RL-style datasets from real MuJoCo rollouts (SPEC.md §6).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use pdt_eval::ars::{self, ArsConfig, ArsRun};
use pdt_eval::collect::{self, Quality};
use pdt_eval::{EnvName, MazeLayout};

use crate::out;
use crate::train_cmds::size_pool;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum QualityArg {
    Random,
    Medium,
    MediumReplay,
    Expert,
    MediumExpert,
}

#[derive(Args, Debug)]
#[command(
    after_help = "Examples:\n  pdt collect hopper --quality medium-replay -o hopper-medium-replay-v2.hdf5\n  \
pdt collect maze2d-umaze --steps 100k -o maze2d-umaze-v1.hdf5"
)]
pub struct CollectArgs {
    /// hopper, halfcheetah, walker2d (gymnasium v4, or -v5), maze2d-umaze|medium|large.
    pub env: String,
    /// The behaviour policy (locomotion; maze2d always uses the waypoint controller).
    #[arg(long, value_enum, default_value = "medium")]
    pub quality: QualityArg,
    /// Episodes to record (locomotion; medium-replay keeps every training rollout unless set).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Transitions to record (maze2d's single stream; default 100k).
    #[arg(long, value_parser = pdt_train::parse_steps)]
    pub steps: Option<u64>,
    /// Seed of the policy training, the resets and the noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Gaussian noise added to medium and expert actions (D4RL's policies are stochastic).
    #[arg(long, default_value_t = 0.1)]
    pub action_noise: f64,
    /// ARS's environment-step budget (default per robot: hopper 2M, others 3M).
    #[arg(long, value_parser = pdt_train::parse_steps)]
    pub budget_steps: Option<u64>,
    /// Where trained ARS policies are cached (default: $XDG_CACHE_HOME/pdt/ars or
    /// ~/.cache/pdt/ars).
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

fn quality(q: QualityArg) -> Quality {
    match q {
        QualityArg::Random => Quality::Random,
        QualityArg::Medium => Quality::Medium,
        QualityArg::MediumReplay => Quality::MediumReplay,
        QualityArg::Expert => Quality::Expert,
        QualityArg::MediumExpert => Quality::MediumExpert,
    }
}

fn cache_dir(arg: &Option<PathBuf>) -> PathBuf {
    if let Some(p) = arg {
        return p.clone();
    }
    let base = std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(|| PathBuf::from(".cache"));
    base.join("pdt").join("ars")
}

/// The cached ARS run for (env, seed, config), training it if needed.
fn ars_run(
    env: EnvName,
    seed: u64,
    cfg: &ArsConfig,
    cache: &std::path::Path,
    quiet: bool,
) -> Result<ArsRun> {
    let key = format!(
        "{}-seed{seed}-n{}-b{}-a{}-nu{}-s{}.json",
        env.display(),
        cfg.directions,
        cfg.top,
        cfg.step_size,
        cfg.noise,
        cfg.budget_steps
    );
    let path = cache.join(key);
    // A missing or unreadable cache entry just means training again.
    if let Ok(text) = std::fs::read_to_string(&path)
        && let Ok(run) = serde_json::from_str::<ArsRun>(&text)
        && &run.config == cfg
        && run.seed == seed
    {
        return Ok(run);
    }
    let bar = pdt_progress::TrainBar::new("ars");
    pdt_train::Observer::start(&bar, 0, cfg.budget_steps);
    let (run, _) = ars::train(env, seed, cfg, None, false, &|it, steps, best| {
        bar.set(
            steps,
            &format!("iteration {it}, best eval return {best:.0}"),
        );
    })?;
    drop(bar);
    if !quiet {
        eprintln!(
            "trained ARS on {} in {:.0} s ({} env steps): expert {:.1}, medium {:.1}; cached in {}",
            run.env,
            run.seconds,
            run.env_steps,
            run.expert().eval_return,
            run.medium().eval_return,
            path.display()
        );
    }
    std::fs::create_dir_all(cache).with_context(|| format!("creating {}", cache.display()))?;
    pdt_data::write_atomic(&path, serde_json::to_string(&run)?.as_bytes())?;
    Ok(run)
}

pub fn collect(args: CollectArgs) -> Result<()> {
    let started = Instant::now();
    size_pool(args.threads)?;
    if args.out.exists() && !args.force {
        bail!("{} exists (use --force to replace it)", args.out.display());
    }
    let env = EnvName::parse(&args.env)?;
    let name = env.display();
    let q = quality(args.quality);
    let (episodes, goals, meta, policy_return) = if let Some(layout) = MazeLayout::of(env.id) {
        let n = args.steps.unwrap_or(100_000) as usize;
        let (stream, goals) = collect::maze_stream(layout, n, args.seed)?;
        let meta = collect::base_metadata(
            &name,
            "waypoint-controller",
            "D4RL waypoint controller (pdt)",
            args.seed,
        );
        (vec![stream], Some(goals), meta, None)
    } else if q == Quality::Random {
        let n = args.episodes.unwrap_or(100);
        let eps = collect::random_episodes(env, n, args.seed)?;
        (
            eps,
            None,
            collect::base_metadata(&name, "random", "uniform random actions", args.seed),
            None,
        )
    } else {
        let mut cfg = ArsConfig::for_env(env);
        if let Some(b) = args.budget_steps {
            cfg.budget_steps = b;
        }
        let run = ars_run(
            env,
            args.seed,
            &cfg,
            &cache_dir(&args.policy_cache),
            args.json,
        )?;
        let mut meta = collect::base_metadata(&name, q.name(), "ARS V2-t (pdt)", args.seed);
        let medium = run.medium().clone();
        let expert = run.expert().clone();
        let n = args.episodes.unwrap_or(100);
        let eps = match q {
            Quality::MediumReplay => {
                // Re-run training up to the medium policy, keeping every rollout: the same seed
                // replays the same run.
                let (_, kept) = ars::train(
                    env,
                    args.seed,
                    &cfg,
                    Some(medium.iteration),
                    true,
                    &|_, _, _| {},
                )?;
                match args.episodes {
                    Some(n) if n < kept.len() => {
                        let stride = kept.len() as f64 / n as f64;
                        (0..n)
                            .map(|i| kept[(i as f64 * stride) as usize].clone())
                            .collect()
                    }
                    _ => kept,
                }
            }
            Quality::Medium => {
                collect::policy_episodes(env, &medium.policy, n, args.seed, args.action_noise)?
            }
            Quality::Expert => {
                collect::policy_episodes(env, &expert.policy, n, args.seed, args.action_noise)?
            }
            _ => {
                let mut e = collect::policy_episodes(
                    env,
                    &medium.policy,
                    n / 2,
                    args.seed,
                    args.action_noise,
                )?;
                e.extend(collect::policy_episodes(
                    env,
                    &expert.policy,
                    n - n / 2,
                    args.seed ^ 1,
                    args.action_noise,
                )?);
                e
            }
        };
        meta.insert(
            "policy".into(),
            collect::policy_metadata(collect::pick(&run, q)),
        );
        if q == Quality::MediumExpert {
            meta.insert("expert_policy".into(), collect::policy_metadata(&expert));
        }
        (
            eps,
            None,
            meta,
            Some((medium.eval_return, expert.eval_return)),
        )
    };
    let file = collect::to_d4rl(&episodes, goals.as_deref(), meta)?;
    pdt_data::write_d4rl_atomic(&args.out, &file, pdt_data::WriteOptions::default())?;

    // Per trajectory as `pdt convert` will split them (maze2d's stream splits at goal changes).
    let mut returns = Vec::new();
    let mut acc = None;
    for t in episodes.iter().flatten() {
        *acc.get_or_insert(0.0) += t.reward;
        if t.terminated || t.truncated {
            returns.extend(acc.take());
        }
    }
    returns.extend(acc);
    let n_steps: usize = episodes.iter().map(Vec::len).sum();
    let mean = returns.iter().sum::<f64>() / returns.len().max(1) as f64;
    let max = returns.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let min = returns.iter().copied().fold(f64::INFINITY, f64::min);
    let reference = env.id.reference();
    let summary = serde_json::json!({
        "env": name,
        "quality": if env.is_maze() { "waypoint-controller" } else { q.name() },
        "out": args.out.display().to_string(),
        "trajectories": returns.len(),
        "transitions": n_steps,
        "return_mean": mean,
        "return_min": min,
        "return_max": max,
        "d4rl_normalized_mean": reference.normalize(mean),
        "policy_eval_return": policy_return.map(|(m, e)| serde_json::json!({"medium": m, "expert": e})),
        "seed": args.seed,
        "wall_time": started.elapsed().as_secs_f64(),
    });
    if args.json {
        return out(&serde_json::to_string_pretty(&summary)?);
    }
    out(&format!(
        "collected {} -> {}: {} trajectories, {} transitions, return mean {:.1} (min {:.1}, max {:.1}; D4RL-normalized {:.1}) in {:.1} s",
        name,
        args.out.display(),
        returns.len(),
        n_steps,
        mean,
        min,
        max,
        reference.normalize(mean),
        started.elapsed().as_secs_f64()
    ))
}
