//! `pdt env list|replay`: the simulated environments, and replaying recorded actions from
//! recorded states (how the conformance test compares pdt with gymnasium).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use pdt_env::{EnvName, KitchenOptions, MadeEnv};
use serde::{Deserialize, Serialize};

use crate::out;

#[derive(Subcommand, Debug)]
pub enum EnvCommand {
    /// The environments pdt simulates, with their dimensions and episode lengths.
    List(ListArgs),
    /// Replay recorded actions from recorded initial states and print what pdt's env returns.
    ///
    /// Input JSON: {"env": "Hopper-v4", "episodes": [{"qpos": [..], "qvel": [..],
    /// "actions": [[..], ..]}]}. An episode without qpos and qvel starts from `reset(seed)`
    /// ("seed": N; FrankaKitchen-v1's noise then follows numpy's stream for N, as
    /// gymnasium-robotics' does). "options": {..} takes FrankaKitchen-v1's keyword arguments
    /// (tasks_to_complete, robot_noise_ratio, object_noise_ratio, remove_task_when_completed,
    /// terminate_on_tasks_completed, max_episode_steps). Output JSON: per episode "obs0",
    /// "obs", "rewards", "terminated", "truncated", "error" if the env refused a step, and for
    /// kitchen "infos" (each step's task completions); kitchen's obs is gymnasium-robotics'
    /// 59-dim `observation`.
    Replay(ReplayArgs),
    /// Time raw stepping with uniform random actions on one thread (resetting at episode ends).
    Bench(BenchArgs),
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// The environment (hopper, HalfCheetah-v5, maze2d-umaze, ...).
    pub env: String,
    /// Steps to time.
    #[arg(long, default_value_t = 100_000)]
    pub steps: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct ListArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct ReplayArgs {
    /// The recorded episodes (JSON, as above).
    pub file: PathBuf,
}

#[derive(Deserialize)]
struct Recorded {
    env: String,
    #[serde(default)]
    options: Option<KitchenOptions>,
    episodes: Vec<RecordedEpisode>,
}

#[derive(Deserialize)]
struct RecordedEpisode {
    #[serde(default)]
    seed: Option<u64>,
    #[serde(default)]
    qpos: Option<Vec<f64>>,
    #[serde(default)]
    qvel: Option<Vec<f64>>,
    actions: Vec<Vec<f32>>,
}

/// The observation as the reference returns it (kitchen's: gymnasium-robotics' 59).
fn seen(env: &MadeEnv, obs: Vec<f64>) -> Vec<f64> {
    env.kitchen().map_or(obs, |k| k.observation().to_vec())
}

/// Kitchen's `info`: its task lists after a step.
fn info(env: &MadeEnv) -> Option<serde_json::Value> {
    env.kitchen().map(|k| {
        serde_json::json!({
            "tasks_to_complete": k.tasks_to_complete(),
            "step_task_completions": k.step_task_completions(),
            "episode_task_completions": k.episode_task_completions(),
        })
    })
}

#[derive(Serialize)]
struct Replayed {
    obs0: Vec<f64>,
    obs: Vec<Vec<f64>>,
    rewards: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    infos: Vec<serde_json::Value>,
    #[serde(skip_serializing_if = "Option::is_none")]
    error: Option<String>,
}

pub fn run(cmd: EnvCommand) -> Result<()> {
    match cmd {
        EnvCommand::List(args) => list(args),
        EnvCommand::Replay(args) => replay(args),
        EnvCommand::Bench(args) => bench(args),
    }
}

fn list(args: ListArgs) -> Result<()> {
    let names = [
        "HalfCheetah-v4",
        "HalfCheetah-v5",
        "Hopper-v4",
        "Hopper-v5",
        "Walker2d-v4",
        "Walker2d-v5",
        "maze2d-umaze",
        "maze2d-medium",
        "maze2d-large",
        "FrankaKitchen-v1",
    ];
    let mut rows = Vec::new();
    for name in names {
        let env = match pdt_env::make(name) {
            Ok(env) => env,
            // Kitchen's scene comes from an optional wheel: say why it is missing, list the rest.
            Err(e @ pdt_env::EnvError::Unsupported { .. }) => {
                eprintln!("note: {e}");
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        rows.push(serde_json::json!({
            "env": env.name(),
            "obs_dim": env.obs_dim(),
            "act_dim": env.act_dim(),
            "dt": env.dt(),
            "max_episode_steps": env.max_episode_steps(),
        }));
    }
    if args.json {
        return out(&serde_json::to_string_pretty(&rows)?);
    }
    let mut text = format!(
        "{:<18} {:>4} {:>4} {:>7} {:>10}\n",
        "env", "obs", "act", "dt", "max steps"
    );
    for r in &rows {
        text += &format!(
            "{:<18} {:>4} {:>4} {:>7} {:>10}\n",
            r["env"].as_str().unwrap_or_default(),
            r["obs_dim"].to_string(),
            r["act_dim"].to_string(),
            r["dt"].to_string(),
            r["max_episode_steps"].to_string()
        );
    }
    out(&text)
}

fn replay(args: ReplayArgs) -> Result<()> {
    let text = std::fs::read_to_string(&args.file)
        .with_context(|| format!("reading {}", args.file.display()))?;
    let rec: Recorded = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a recorded-episodes JSON", args.file.display()))?;
    let name = EnvName::parse(&rec.env)?;
    let mut env = pdt_env::make_with(name, rec.options)?;
    let mut episodes = Vec::new();
    for (i, ep) in rec.episodes.into_iter().enumerate() {
        let obs0 = match (&ep.qpos, &ep.qvel) {
            // gymnasium's reset: mj_resetData, then set_state.
            (Some(qpos), Some(qvel)) => {
                env.env_mut().reset(Some(ep.seed.unwrap_or(0)));
                env.env_mut().set_state(qpos, qvel)?
            }
            (None, None) => env.env_mut().reset(ep.seed),
            _ => anyhow::bail!(
                "{}: episode {i} gives one of qpos and qvel; give both, or neither to start \
                 from reset(seed)",
                args.file.display()
            ),
        };
        let mut r = Replayed {
            obs0: seen(&env, obs0),
            obs: Vec::new(),
            rewards: Vec::new(),
            terminated: Vec::new(),
            truncated: Vec::new(),
            infos: Vec::new(),
            error: None,
        };
        for a in &ep.actions {
            match env.env_mut().step(a) {
                Ok(step) => {
                    r.obs.push(seen(&env, step.obs));
                    r.rewards.push(step.reward);
                    r.terminated.push(step.terminated);
                    r.truncated.push(step.truncated);
                    r.infos.extend(info(&env));
                }
                Err(e) => {
                    r.error = Some(e.to_string());
                    break;
                }
            }
        }
        episodes.push(r);
    }
    out(&serde_json::to_string(&serde_json::json!({
        "env": env.env().name(),
        "episodes": episodes,
    }))?)
}

fn bench(args: BenchArgs) -> Result<()> {
    use rand::{RngExt, SeedableRng};
    let mut env = pdt_env::make(&args.env)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(args.seed);
    let n = env.act_dim();
    env.reset(Some(args.seed));
    let mut episodes = 1;
    let started = std::time::Instant::now();
    for _ in 0..args.steps {
        let a: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let s = env.step(&a)?;
        if s.terminated || s.truncated {
            env.reset(None);
            episodes += 1;
        }
    }
    let secs = started.elapsed().as_secs_f64();
    let v = serde_json::json!({
        "env": env.name(),
        "steps": args.steps,
        "episodes": episodes,
        "seconds": secs,
        "steps_per_s": args.steps as f64 / secs.max(1e-9),
    });
    if args.json {
        return out(&v.to_string());
    }
    out(&format!(
        "{}: {} steps ({} episodes) in {:.2} s: {:.0} steps/s",
        v["env"].as_str().unwrap_or_default(),
        args.steps,
        episodes,
        secs,
        args.steps as f64 / secs.max(1e-9)
    ))
}
