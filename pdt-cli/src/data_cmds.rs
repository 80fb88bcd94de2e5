//! `pdt convert`, `pdt inspect`, `pdt export`.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::Args;
use pdt_data::{ConvertOptions, Dataset, EnvId, ExportOptions, Manifest, WriteOptions};
use serde::Serialize;

use crate::out;
use pdt_progress::Bars;

fn parse_env(s: &str) -> Result<EnvId, String> {
    s.parse::<EnvId>().map_err(|e| e.to_string())
}

#[derive(Args, Debug)]
#[command(
    after_help = "Examples:\n  pdt convert hopper-medium-replay-v2.hdf5 -o data/hopper-mr\n  \
pdt convert my_log.hdf5 -o data/mine --env walker2d --force"
)]
pub struct ConvertArgs {
    /// A D4RL HDF5 file (float32 or float64; gzip, chunked or contiguous), or a Minari
    /// dataset's directory (the one holding data/main_data.hdf5 and data/metadata.json).
    pub input: PathBuf,
    /// Output directory; must not exist unless --force.
    #[arg(short, long)]
    pub out: PathBuf,
    /// The environment (halfcheetah, hopper, walker2d, maze2d-umaze, maze2d-medium,
    /// maze2d-large, kitchen). From a Minari dataset's env_spec, else guessed from the file
    /// name, else from the file's metadata/env (what `pdt collect` writes), when omitted.
    #[arg(long, value_parser = parse_env)]
    pub env: Option<EnvId>,
    /// Replace the output directory if it exists.
    #[arg(long)]
    pub force: bool,
    /// Start a new shard after this many MiB of (uncompressed) trajectories.
    #[arg(long, default_value_t = pdt_data::DEFAULT_SHARD_MIB, value_parser = clap::value_parser!(u64).range(1..))]
    pub shard_mib: u64,
    /// Kitchen only: the rewards the dataset carries, computed from its states. `ordered` (the
    /// default, the paper's): +1 when the next of microwave, kettle, light switch, slide
    /// cabinet completes; `once` (D4RL's): +1 the first time each completes; `count`
    /// (Minari's): how many are complete at each step.
    #[arg(long, value_name = "ordered|once|count")]
    pub kitchen_reward: Option<pdt_data::kitchen::KitchenReward>,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
}

pub fn convert(args: ConvertArgs) -> Result<()> {
    let env = pdt_data::env_for(&args.input, args.env)?;
    let opts = ConvertOptions {
        force: args.force,
        shard_bytes: args.shard_mib << 20,
        cancel: crate::stop(),
        kitchen_reward: args.kitchen_reward,
        ..ConvertOptions::new(env)
    };
    let started = Instant::now();
    let report = {
        let bars = Bars::new();
        pdt_data::convert(&args.input, &args.out, &opts, &bars)?
    };
    let seconds = started.elapsed().as_secs_f64();
    let m = &report.manifest;
    if args.json {
        return out(&serde_json::to_string_pretty(&report.to_json(
            &args.input,
            &args.out,
            seconds,
        ))?);
    }
    let mut text = format!(
        "converted {} -> {} in {seconds:.2} s\n{}",
        args.input.display(),
        args.out.display(),
        describe(m)
    );
    text.push_str(&format!(
        "\nsize         {} -> {} ({} shard{})",
        mib(report.source_bytes),
        mib(report.output_bytes),
        m.shards.len(),
        if m.shards.len() == 1 { "" } else { "s" }
    ));
    text.push_str(&format!(
        "\nmetadata     {} arrays kept",
        report.metadata_arrays
    ));
    if !report.ignored_keys.is_empty() {
        text.push_str(&format!(
            "\nignored      {}",
            report.ignored_keys.join(", ")
        ));
    }
    out(&text)
}

fn mib(bytes: u64) -> String {
    format!("{:.1} MiB", bytes as f64 / (1u64 << 20) as f64)
}

/// The human summary shared by `convert` and `inspect`.
fn describe(m: &Manifest) -> String {
    let infos: Vec<String> = m
        .infos
        .iter()
        .map(|i| format!("{} {}{:?}", i.name, i.dtype.name(), i.shape))
        .collect();
    let r = &m.returns;
    let norm = |x: f64| m.reference.normalize(x);
    format!(
        "env          {}\n\
         trajectories {} ({} truncated), longest {}\n\
         transitions  {}\n\
         dims         obs {}, act {}{}\n\
         infos        {}\n\
         return       min {:.1}  mean {:.1}  max {:.1}  (D4RL-normalized {:.1} / {:.1} / {:.1})\n\
         source       {} (sha256 {})",
        m.env,
        m.n_trajectories,
        m.truncated_trajectories,
        m.max_trajectory_length,
        m.n_transitions,
        m.obs_dim,
        m.act_dim,
        if m.has_next_observations {
            ", next_observations"
        } else {
            ""
        },
        if infos.is_empty() {
            "none".into()
        } else {
            infos.join(", ")
        },
        r.min,
        r.mean,
        r.max,
        norm(r.min),
        norm(r.mean),
        norm(r.max),
        m.source_file,
        &m.source_sha256[..m.source_sha256.len().min(16)],
    )
}

#[derive(Args, Debug)]
#[command(
    after_help = "Examples:\n  pdt inspect data/hopper-mr\n  pdt inspect data/hopper-mr --verify --json"
)]
pub struct InspectArgs {
    /// A directory written by `pdt convert`, or a registry name (`pdt datasets list`).
    #[arg(value_parser = crate::dataset_arg)]
    pub dir: PathBuf,
    /// Read every shard and check the data against the manifest's content hash.
    #[arg(long)]
    pub verify: bool,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Verify {
    ok: bool,
    /// Seconds to read and decode every shard into memory.
    read_s: f64,
    /// Seconds to re-encode and hash the data.
    hash_s: f64,
    /// Mean nanoseconds of one random `Dataset::get` (a trajectory view) after loading.
    get_ns: f64,
    content_sha256: String,
}

pub fn inspect(args: InspectArgs) -> Result<()> {
    let manifest = Manifest::read(&args.dir)?;
    let verify = if args.verify {
        let started = Instant::now();
        let data = Dataset::open(&args.dir)?;
        let read_s = started.elapsed().as_secs_f64();
        let get_ns = time_random_access(&data);
        let started = Instant::now();
        let hash = data.content_sha256();
        let v = Verify {
            ok: hash == manifest.content_sha256,
            read_s,
            hash_s: started.elapsed().as_secs_f64(),
            get_ns,
            content_sha256: hash,
        };
        if !v.ok {
            bail!(
                "{}: content hash {} differs from the manifest's {}; the dataset was modified or is corrupt",
                args.dir.display(),
                v.content_sha256,
                manifest.content_sha256
            );
        }
        Some(v)
    } else {
        None
    };
    if args.json {
        #[derive(Serialize)]
        struct Json<'a> {
            #[serde(flatten)]
            summary: pdt_data::ManifestSummary<'a>,
            #[serde(skip_serializing_if = "Option::is_none")]
            verify: Option<Verify>,
        }
        return out(&serde_json::to_string_pretty(&Json {
            summary: manifest.summary(),
            verify,
        })?);
    }
    let mut text = format!(
        "dataset      {}\n{}",
        args.dir.display(),
        describe(&manifest)
    );
    text.push_str(&format!(
        "\nshards       {} ({})",
        manifest.shards.len(),
        mib(manifest.shards.iter().map(|s| s.bytes).sum())
    ));
    let plan = manifest.memory_plan();
    text.push_str(&format!(
        "\nmemory       {} opened whole, {} reward-free (pre-training)",
        mib(plan.dataset),
        mib(plan.reward_free)
    ));
    if let Some(v) = verify {
        text.push_str(&format!(
            "\nverified     content sha256 {} (read {:.3} s, hash {:.3} s, random access {:.0} ns)",
            &v.content_sha256[..16],
            v.read_s,
            v.hash_s,
            v.get_ns
        ));
    }
    out(&text)
}

/// Mean time of `Dataset::get` over a fixed pseudo-random order, touching each trajectory's
/// last step so the access cannot be optimised away.
fn time_random_access(data: &Dataset) -> f64 {
    let n = data.len();
    let reps = 100_000usize;
    let started = Instant::now();
    let mut touch = 0.0f32;
    let mut i = 0usize;
    for _ in 0..reps {
        i = (i
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407))
            % n.max(1);
        if let Some(t) = data.get(i) {
            touch += t.steps.observation(t.len() - 1)[0] + t.rewards[t.len() - 1];
        }
    }
    std::hint::black_box(touch);
    started.elapsed().as_secs_f64() * 1e9 / reps as f64
}

#[derive(Args, Debug)]
#[command(after_help = "Example:\n  pdt export data/hopper-mr -o hopper-medium-replay-v2.hdf5")]
pub struct ExportArgs {
    /// A directory written by `pdt convert`, or a registry name (`pdt datasets list`).
    #[arg(value_parser = crate::dataset_arg)]
    pub dir: PathBuf,
    /// The HDF5 file to write (d4rl), or the datasets root to write into (minari: the dataset
    /// goes to OUT/<dataset-id>/data/, and `MINARI_DATASETS_PATH=OUT` loads it); must not
    /// exist unless --force.
    #[arg(short, long)]
    pub out: PathBuf,
    /// d4rl: one HDF5 file in D4RL's layout; minari: a Minari dataset.
    #[arg(long, value_enum, default_value = "d4rl")]
    pub format: ExportFormat,
    /// The Minari dataset id (namespace/name-vN); default pdt/<env>/<dataset dir name>-v0.
    #[arg(long)]
    pub dataset_id: Option<String>,
    /// The gymnasium version of the env written into the Minari env_spec (pdt simulates v4 by
    /// default; Minari's own mujoco datasets are v5).
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u32).range(4..=5))]
    pub gym_version: u32,
    /// Replace the output file if it exists.
    #[arg(long)]
    pub force: bool,
    /// gzip level of the arrays (0 = uncompressed, contiguous).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(0..=9))]
    pub gzip: u32,
}

#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum ExportFormat {
    D4rl,
    Minari,
}

pub fn export(args: ExportArgs) -> Result<()> {
    let started = Instant::now();
    if let ExportFormat::Minari = args.format {
        let id = args.dataset_id.as_deref();
        let (written, id) =
            pdt_data::export_minari(&args.dir, &args.out, id, args.gym_version, args.force)
                .with_context(|| format!("exporting {}", args.dir.display()))?;
        return out(&format!(
            "exported {} -> {} (Minari dataset '{id}'; MINARI_DATASETS_PATH={} loads it) in {:.2} s",
            args.dir.display(),
            written.display(),
            args.out.display(),
            started.elapsed().as_secs_f64()
        ));
    }
    let opts = ExportOptions {
        force: args.force,
        hdf5: WriteOptions { gzip: args.gzip },
        cancel: crate::stop(),
    };
    let size = {
        let bars = Bars::new();
        pdt_data::export(&args.dir, &args.out, opts, &bars)
            .with_context(|| format!("exporting {}", args.dir.display()))?
    };
    out(&format!(
        "exported {} -> {} ({}) in {:.2} s",
        args.dir.display(),
        args.out.display(),
        mib(size),
        started.elapsed().as_secs_f64()
    ))
}
