//! `pdt datasets list|build|path`: the paper's datasets by name (datasets/registry.toml).

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::{Args, Subcommand};
use pdt_collect::registry::{self, BuildOptions, BuildReport, Entry, human_duration};
use pdt_collect::{Behaviour, CollectObserver, default_cache_dir};
use pdt_progress::Bars;

use crate::collect_cmds::CollectBar;
use crate::flags::size_pool;
use crate::out;

#[derive(Subcommand, Debug)]
pub enum DatasetsCommand {
    /// The registry's datasets: recipe, whether built, size, what a build costs.
    List(ListArgs),
    /// Build registry datasets into the cache (collect in MuJoCo, then convert); an interrupted
    /// build resumes.
    #[command(
        after_help = "Examples:\n  pdt datasets build pdt/hopper-medium-v0\n  \
pdt datasets build --all --jobs 2\n  \
pdt datasets build pdt/walker2d-medium-replay-v0 --transitions 20k --dir /tmp/small"
    )]
    Build(BuildArgs),
    /// Print where a built dataset is (what `--data` takes; the name itself works too).
    Path(PathArgs),
}

#[derive(Args, Debug)]
pub struct CacheArgs {
    /// The datasets cache (default: $PDT_DATASETS_DIR, else $XDG_CACHE_HOME/pdt/datasets or
    /// ~/.cache/pdt/datasets). `--data NAME` looks only in the default.
    #[arg(long)]
    pub dir: Option<PathBuf>,
}

impl CacheArgs {
    fn root(&self) -> PathBuf {
        self.dir.clone().unwrap_or_else(registry::datasets_dir)
    }
}

#[derive(Args, Debug)]
pub struct ListArgs {
    #[command(flatten)]
    pub cache: CacheArgs,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct BuildArgs {
    /// Registry names (`pdt datasets list`).
    #[arg(required_unless_present = "all", conflicts_with = "all")]
    pub names: Vec<String>,
    /// Every registry dataset.
    #[arg(long)]
    pub all: bool,
    /// Robots built side by side (one robot's datasets share its policies and go in turn).
    #[arg(long, default_value_t = 1)]
    pub jobs: usize,
    /// Another size than the registry's (tests, quick looks); the build says it is resized.
    #[arg(long, value_parser = pdt_train::parse_steps)]
    pub transitions: Option<u64>,
    /// Build again even when built.
    #[arg(long)]
    pub force: bool,
    #[command(flatten)]
    pub cache: CacheArgs,
    /// Where trained ARS policies and SAC runs are kept (as `pdt collect --policy-cache`).
    #[arg(long)]
    pub policy_cache: Option<PathBuf>,
    /// Compute threads (default: every core). The data does not depend on it.
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Print one JSON array of build reports on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct PathArgs {
    /// A registry name.
    pub name: String,
    #[command(flatten)]
    pub cache: CacheArgs,
}

pub fn run(cmd: DatasetsCommand) -> Result<()> {
    match cmd {
        DatasetsCommand::List(args) => list(args),
        DatasetsCommand::Build(args) => build(args),
        DatasetsCommand::Path(args) => path(args),
    }
}

/// "halfcheetah medium, SAC, shipped policies, seed 0, 1M transitions" (`transitions`
/// overriding the registry's size).
fn recipe(e: &Entry, transitions: Option<u64>) -> String {
    let size = match transitions.or(e.transitions) {
        Some(n) if n % 1_000_000 == 0 => format!("{}M transitions", n / 1_000_000),
        Some(n) if n % 1000 == 0 => format!("{}k transitions", n / 1000),
        Some(n) => format!("{n} transitions"),
        None => "whole replay".to_string(),
    };
    let quality = e.quality_name();
    let what = match (e.behaviour, &e.policies) {
        (Some(Behaviour::Sac), Some(_)) => format!("{} {quality}, SAC, shipped policies", e.env),
        (Some(b), _) => format!("{} {quality}, {}", e.env, b.name().to_uppercase()),
        (None, _) if e.env == pdt_data::EnvId::Kitchen => {
            format!("{} {quality}, scripted controller", e.env)
        }
        (None, _) => format!("{}, waypoint controller", e.env),
    };
    format!("{what}, seed {}, {size}", e.seed)
}

fn list(args: ListArgs) -> Result<()> {
    let root = args.cache.root();
    let entries = registry::entries()?;
    if args.json {
        return out(&serde_json::to_string_pretty(&registry::listing(&root)?)?);
    }
    let mut text = format!(
        "datasets in {} (pdt's regenerations in MuJoCo, not D4RL's files)\n",
        root.display()
    );
    for e in entries {
        let state = match e.built(&root) {
            Some(r) => format!(
                "built, {:.0} MiB{}",
                r.bytes as f64 / (1 << 20) as f64,
                if r.resized {
                    format!(" (resized: {} transitions)", r.collect.transitions)
                } else {
                    String::new()
                }
            ),
            None => match e.build_seconds {
                Some(s) => format!("not built (about {} to build)", human_duration(s)),
                None => "not built".to_string(),
            },
        };
        text.push_str(&format!("{:<32} {:<64} {state}\n", e.name, recipe(e, None)));
    }
    out(&text)
}

fn path(args: PathArgs) -> Result<()> {
    let dir = registry::built_dir(&args.name, &args.cache.root())?;
    out(&dir.display().to_string())
}

/// One collect bar per dataset and one conversion bar for all.
pub struct BuildBars {
    collect: Vec<(String, CollectBar)>,
    convert: Bars,
    transitions: Option<u64>,
    quiet: bool,
}

impl registry::BuildObserver for BuildBars {
    fn collecting(&self, entry: &Entry) -> &dyn CollectObserver {
        if !self.quiet {
            eprintln!(
                "{}: collecting ({})",
                entry.name,
                recipe(entry, self.transitions)
            );
        }
        self.collect
            .iter()
            .find(|(n, _)| *n == entry.name)
            .map(|(_, b)| b as &dyn CollectObserver)
            .unwrap_or(&())
    }

    fn converting(&self, _entry: &Entry) -> &dyn pdt_data::Progress {
        &self.convert
    }

    fn done(&self, r: &BuildReport, was_built: bool) {
        if self.quiet {
            return;
        }
        let s = &r.collect;
        let verdict = match r.sha256_matches {
            Some(true) => ", sha256 as the registry's",
            Some(false) => ", sha256 NOT the registry's (another MuJoCo or CPU?)",
            None => "",
        };
        eprintln!(
            "{}: {} {} trajectories, {} transitions, return {:.1} / {:.1} / {:.1} (D4RL-normalized mean {:.1}){verdict}; {}",
            r.name,
            if was_built { "already built:" } else { "built" },
            s.trajectories,
            s.transitions,
            s.return_min,
            s.return_mean,
            s.return_max,
            s.d4rl_normalized_mean,
            r.path.display()
        );
    }
}

impl BuildBars {
    /// The bars of one dataset's build (an experiment's build job, `pdt.datasets.build`), at
    /// `transitions` when resized.
    pub fn one(entry: &Entry, transitions: Option<u64>) -> BuildBars {
        BuildBars {
            collect: vec![(entry.name.clone(), CollectBar::new(false))],
            convert: Bars::new(),
            transitions,
            quiet: false,
        }
    }
}

fn build(args: BuildArgs) -> Result<()> {
    size_pool(args.threads)?;
    let all = registry::entries()?;
    let entries: Vec<&Entry> = if args.all {
        all.iter().collect()
    } else {
        args.names
            .iter()
            .map(|n| registry::get(n))
            .collect::<pdt_collect::Result<_>>()?
    };
    let opts = BuildOptions {
        root: args.cache.root(),
        policy_cache: args.policy_cache.clone().unwrap_or_else(default_cache_dir),
        transitions: args.transitions,
        force: args.force,
        cancel: crate::stop(),
    };
    let bars = BuildBars {
        collect: entries
            .iter()
            .map(|e| (e.name.clone(), CollectBar::new(args.json)))
            .collect(),
        convert: Bars::new(),
        transitions: args.transitions,
        quiet: args.json,
    };
    let results = registry::build_all(&entries, &opts, args.jobs, &bars);
    drop(bars);
    let mut reports = Vec::new();
    let mut failed = Vec::new();
    for (e, r) in entries.iter().zip(results) {
        match r {
            Ok(r) => reports.push(r),
            Err(err) => failed.push(format!("{}: {err}", e.name)),
        }
    }
    if args.json {
        out(&serde_json::to_string_pretty(&reports)?)?;
    }
    match failed.len() {
        0 => Ok(()),
        1 => bail!("{}", failed[0]),
        n => bail!("{n} datasets failed to build: {}", failed.join("; ")),
    }
}
