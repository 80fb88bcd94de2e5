//! `pdt-fuzz`: pdt's readers fed seeded mutations of real files, on stable Rust.
//!
//! ```text
//! pdt-fuzz TARGET|all --corpus DIR [--seconds 20] [--seed 0] [--work DIR] [--crashes DIR]
//! pdt-fuzz --replay fuzz/crashes/TARGET@SEED@RUN-EXEC --corpus DIR
//! ```
//!
//! Each target reads one kind of input the way a pdt command does: D4RL HDF5 files and Minari
//! datasets (`pdt convert`), MCAP shards and manifests (`Dataset::open`, then every trajectory),
//! `.mpk` checkpoints (`Policy::read`, `pdt checkpoint`), config and experiment TOML, and
//! recorded episodes (`pdt env replay`). The corpus (`tests/faults/make_corpus.py`) holds real
//! files: h5py-written D4RL and Minari data, their conversions, trained checkpoints, the
//! repository's configs and experiments. An input is a corpus file with a few mutations
//! (bit flips, interesting integers, cuts, duplicated or removed spans, splices with another
//! file, TOML tokens) written where the reader expects its file; a clean error is the expected
//! outcome. A failure is a panic or an input that runs over 10 s: the input is kept under
//! `--crashes`, and the exit status is 1. `just fuzz` runs it under `ulimit -v` (3 GB of
//! address space), so an allocation over 2 GB, a length read from a file and trusted, aborts
//! the process; every input is written to `--crashes` before it runs and removed once it read
//! cleanly, so the one that aborted stays there.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

const HANG_LIMIT: Duration = Duration::from_secs(10);

/// Where the input being read is kept, for the message of a hang.
static CURRENT: Mutex<Option<PathBuf>> = Mutex::new(None);

/// One kind of input: which corpus files seed it, which file of a seed is mutated, and how
/// pdt reads it.
struct Target {
    name: &'static str,
    /// Corpus subdirectory; each entry (a file, or a directory for datasets) is one seed.
    seeds: &'static str,
    /// Inside a directory seed, the file that is mutated (`None`: the seed is the file).
    mutate: Option<&'static str>,
    /// The file name the reader is given (the extension matters to some readers).
    file_name: &'static str,
    text: bool,
    read: fn(&Path),
}

fn targets() -> Vec<Target> {
    vec![
        Target {
            name: "d4rl",
            seeds: "d4rl",
            mutate: None,
            file_name: "hopper-medium-v2.hdf5",
            text: false,
            read: |p| {
                if let Ok(src) = pdt_data::read_d4rl(p) {
                    let s = &src.data.steps;
                    let _ = pdt_data::split_trajectories(&s.terminals, &s.timeouts);
                }
                convert(p);
            },
        },
        Target {
            name: "minari",
            seeds: "minari",
            mutate: Some("data/main_data.hdf5"),
            file_name: "dataset",
            text: false,
            read: convert,
        },
        Target {
            name: "shard",
            seeds: "datasets",
            mutate: Some("shard-00000.mcap"),
            file_name: "dataset",
            text: false,
            read: read_dataset,
        },
        Target {
            name: "manifest",
            seeds: "datasets",
            mutate: Some("manifest.json"),
            file_name: "dataset",
            text: true,
            read: read_dataset,
        },
        Target {
            name: "checkpoint",
            seeds: "checkpoints",
            mutate: None,
            file_name: "ckpt.mpk",
            text: false,
            read: |p| {
                let _ = pdt_eval::Policy::read(p);
                cli(&["checkpoint", &p.display().to_string(), "--json"]);
            },
        },
        Target {
            name: "config",
            seeds: "configs",
            mutate: None,
            file_name: "config.toml",
            text: true,
            read: |p| {
                if let Ok(c) = pdt_train::TrainConfig::from_toml_file(p) {
                    let _ = c.validate();
                }
                if let Ok(c) = pdt_rl::RlConfig::from_toml_file(p) {
                    let _ = c.validate();
                }
            },
        },
        Target {
            name: "experiment",
            seeds: "experiments",
            mutate: None,
            file_name: "experiment.toml",
            text: true,
            read: |p| {
                if let Ok(x) = pdt_lab::experiment::Experiment::load(p) {
                    let runs = p.with_file_name("runs");
                    let _ = x.plan_under(&runs, Some(1), 1);
                }
            },
        },
        Target {
            name: "recording",
            seeds: "recordings",
            mutate: None,
            file_name: "episodes.json",
            text: true,
            read: |p| cli(&["env", "replay", &p.display().to_string()]),
        },
    ]
}

/// `pdt convert INPUT -o converted --force`, beside the input.
fn convert(p: &Path) {
    let out = p.with_file_name("converted").display().to_string();
    cli(&["convert", &p.display().to_string(), "-o", &out, "--force"]);
}

/// A dataset as training reads it: opened (every shard decoded and checked), every trajectory
/// touched, the statistics and a labelled subset taken.
fn read_dataset(dir: &Path) {
    let Ok(data) = pdt_data::Dataset::open(dir) else {
        return;
    };
    for t in data.iter() {
        let _ = t.total_return();
        if !t.is_empty() {
            let _ = (t.steps.observation(0), t.steps.action(t.len() - 1));
        }
    }
    let _ = data.state_mean_std();
    let _ = data.labelled(pdt_data::Subset::Count(3), 0);
}

/// A `pdt` command line, in this process (its output goes to this process's stdout/stderr).
fn cli(args: &[&str]) {
    let argv = std::iter::once("pdt")
        .chain(args.iter().copied())
        .map(Into::into);
    pdt_cli::run(argv, vec!["pdt".into()]);
}

// ----------------------------------------------------------------------------------------------
// Mutations

const TOKENS: &[&str] = &[
    "nan",
    "inf",
    "-inf",
    "-1",
    "0",
    "1e308",
    "18446744073709551616",
    "9999999999",
    "\"",
    "[",
    "]",
    "=",
    "{",
    "}",
    ",",
    "\n",
    "[[",
    "true",
    "\"all\"",
    "0.0",
    "-0",
    "1_000_000",
    "#",
];
const INTERESTING: &[u64] = &[
    0,
    1,
    0x7f,
    0x80,
    0xff,
    0x7fff,
    0xffff,
    0x7fff_ffff,
    0xffff_ffff,
    u64::MAX,
    1 << 31,
    1 << 40,
];

fn mutate(rng: &mut ChaCha8Rng, data: &mut Vec<u8>, other: &[u8], text: bool) {
    let rounds = 1 + rng.random_range(0..4);
    for _ in 0..rounds {
        let len = data.len();
        match rng.random_range(0..8) {
            0 if len > 0 => {
                let i = rng.random_range(0..len);
                data[i] ^= 1 << rng.random_range(0..8);
            }
            1 if len > 0 => {
                let i = rng.random_range(0..len);
                data[i] = rng.random();
            }
            2 if len >= 8 => {
                let v = INTERESTING[rng.random_range(0..INTERESTING.len())];
                let w = [1, 2, 4, 8][rng.random_range(0..4)];
                let i = rng.random_range(0..=len - w);
                data[i..i + w].copy_from_slice(&v.to_le_bytes()[..w]);
            }
            3 if len > 0 => data.truncate(rng.random_range(0..len)),
            4 if len > 1 => {
                let a = rng.random_range(0..len);
                let b = (a + rng.random_range(1..=len.min(4096))).min(len);
                data.drain(a..b);
            }
            5 if len > 1 => {
                let a = rng.random_range(0..len);
                let b = (a + rng.random_range(1..=len.min(4096))).min(len);
                let span = data[a..b].to_vec();
                let at = rng.random_range(0..=len);
                data.splice(at..at, span);
            }
            6 if !other.is_empty() && len > 0 => {
                let a = rng.random_range(0..other.len());
                let b = (a + rng.random_range(1..=other.len().min(4096))).min(other.len());
                let at = rng.random_range(0..len);
                let end = (at + (b - a)).min(len);
                data.splice(at..end, other[a..b].iter().copied());
            }
            _ if text => {
                let t = TOKENS[rng.random_range(0..TOKENS.len())].as_bytes();
                let at = rng.random_range(0..=len);
                let end = (at + rng.random_range(0..4)).min(len);
                data.splice(at..end, t.iter().copied());
            }
            _ => {}
        }
    }
}

// ----------------------------------------------------------------------------------------------
// The loop

struct Args {
    targets: Vec<String>,
    replay: Option<PathBuf>,
    corpus: PathBuf,
    seconds: f64,
    seed: u64,
    work: PathBuf,
    crashes: PathBuf,
}

fn parse_args() -> Result<Args, String> {
    let mut it = std::env::args().skip(1);
    let mut a = Args {
        targets: Vec::new(),
        replay: None,
        corpus: PathBuf::new(),
        seconds: 20.0,
        seed: 0,
        work: std::env::temp_dir().join(format!("pdt-fuzz-{}", std::process::id())),
        crashes: PathBuf::from("fuzz/crashes"),
    };
    while let Some(arg) = it.next() {
        let mut value = |flag: &str| it.next().ok_or(format!("{flag} needs a value"));
        match arg.as_str() {
            "--corpus" => a.corpus = value("--corpus")?.into(),
            "--seconds" => {
                a.seconds = value("--seconds")?
                    .parse()
                    .map_err(|e| format!("--seconds: {e}"))?
            }
            "--seed" => {
                a.seed = value("--seed")?
                    .parse()
                    .map_err(|e| format!("--seed: {e}"))?
            }
            "--work" => a.work = value("--work")?.into(),
            "--crashes" => a.crashes = value("--crashes")?.into(),
            "--replay" => a.replay = Some(value("--replay")?.into()),
            "-h" | "--help" => return Err(USAGE.into()),
            t if !t.starts_with('-') => a.targets.push(t.into()),
            other => return Err(format!("unknown flag {other}\n{USAGE}")),
        }
    }
    if a.corpus.as_os_str().is_empty() || (a.targets.is_empty() && a.replay.is_none()) {
        return Err(USAGE.into());
    }
    Ok(a)
}

const USAGE: &str = "usage: pdt-fuzz TARGET...|all --corpus DIR [--seconds 20] [--seed 0] [--work DIR] [--crashes DIR]\n\
       pdt-fuzz --replay KEPT_INPUT --corpus DIR\n\
targets: d4rl minari shard manifest checkpoint config experiment recording";

fn copy_tree(from: &Path, to: &Path) -> std::io::Result<()> {
    if from.is_dir() {
        std::fs::create_dir_all(to)?;
        for e in std::fs::read_dir(from)? {
            let e = e?;
            copy_tree(&e.path(), &to.join(e.file_name()))?;
        }
        Ok(())
    } else {
        std::fs::copy(from, to).map(|_| ())
    }
}

/// What one target did.
struct Tally {
    name: &'static str,
    seeds: usize,
    execs: u64,
    failures: Vec<String>,
}

fn fuzz(t: &Target, a: &Args, heartbeat: &Arc<AtomicU64>) -> Result<Tally, String> {
    let dir = a.corpus.join(t.seeds);
    let mut seeds: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map_err(|e| format!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    seeds.sort();
    if seeds.is_empty() {
        return Err(format!("{}: no seed files", dir.display()));
    }
    let bytes_of = |seed: &Path| {
        let f = t.mutate.map_or(seed.to_path_buf(), |m| seed.join(m));
        std::fs::read(&f).map_err(|e| format!("{}: {e}", f.display()))
    };
    let originals: Vec<Vec<u8>> = seeds
        .iter()
        .map(|s| bytes_of(s))
        .collect::<Result<_, _>>()?;
    let work = a.work.join(t.name);
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed ^ fxhash(t.name));
    let mut tally = Tally {
        name: t.name,
        seeds: seeds.len(),
        execs: 0,
        failures: Vec::new(),
    };
    let end = Instant::now() + Duration::from_secs_f64(a.seconds);
    while Instant::now() < end {
        // Each seed once as it is first (the readers' happy path), then mutations.
        let fresh = (tally.execs as usize) < seeds.len();
        let k = match fresh {
            true => tally.execs as usize,
            false => rng.random_range(0..seeds.len()),
        };
        let mut input = originals[k].clone();
        if !fresh {
            let other = &originals[rng.random_range(0..originals.len())];
            mutate(&mut rng, &mut input, other, t.text);
        }
        let given = stage(t, &seeds[k], &input, &work)?;
        let seed_name = seeds[k]
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        // TARGET@SEED@RUN-EXEC: `pdt-fuzz --replay` rebuilds the input from it.
        let kept = a
            .crashes
            .join(format!("{}@{seed_name}@{}-{}", t.name, a.seed, tally.execs));
        *CURRENT.lock().unwrap_or_else(|e| e.into_inner()) = Some(kept.clone());
        keep_for_abort(&kept, &input);
        heartbeat.store(now_ms(), Ordering::Relaxed);
        let outcome = std::panic::catch_unwind(|| (t.read)(&given));
        heartbeat.store(0, Ordering::Relaxed);
        tally.execs += 1;
        match outcome {
            Ok(()) => {
                let _ = std::fs::remove_file(&kept);
            }
            Err(panic) => {
                let msg = pdt_cli::panic_message(&*panic);
                tally
                    .failures
                    .push(format!("panic: {msg} (input: {})", kept.display()));
            }
        }
    }
    *CURRENT.lock().unwrap_or_else(|e| e.into_inner()) = None;
    let _ = std::fs::remove_dir_all(&work);
    Ok(tally)
}

/// Writes `input` where `t`'s reader expects it, in a fresh `work` directory (a directory seed
/// copied whole around it); returns the path the reader is given.
fn stage(t: &Target, seed: &Path, input: &[u8], work: &Path) -> Result<PathBuf, String> {
    let _ = std::fs::remove_dir_all(work);
    std::fs::create_dir_all(work).map_err(|e| format!("{}: {e}", work.display()))?;
    let given = work.join(t.file_name);
    let file = match t.mutate {
        Some(m) => {
            copy_tree(seed, &given).map_err(|e| format!("{}: {e}", seed.display()))?;
            given.join(m)
        }
        None => given.clone(),
    };
    std::fs::write(&file, input).map_err(|e| format!("{}: {e}", file.display()))?;
    Ok(given)
}

/// Runs one kept input again, its panic (and backtrace, with `RUST_BACKTRACE=1`) not caught.
fn replay(kept: &Path, a: &Args) -> Result<(), String> {
    let name = kept
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut parts = name.split('@');
    let (Some(target), Some(seed)) = (parts.next(), parts.next()) else {
        return Err(format!("{name}: not a kept input (TARGET@SEED@RUN-EXEC)"));
    };
    let all = targets();
    let t = all
        .iter()
        .find(|t| t.name == target)
        .ok_or(format!("{name}: unknown target {target}"))?;
    let input = std::fs::read(kept).map_err(|e| format!("{}: {e}", kept.display()))?;
    let given = stage(
        t,
        &a.corpus.join(t.seeds).join(seed),
        &input,
        &a.work.join(t.name),
    )?;
    (t.read)(&given);
    eprintln!("pdt-fuzz: {name} read without a panic");
    Ok(())
}

/// The input is written where a failure keeps it before it runs: a hang or an allocation
/// past the address-space limit ends the process, and must not take the input with it.
fn keep_for_abort(path: &Path, input: &[u8]) {
    if let Some(d) = path.parent() {
        let _ = std::fs::create_dir_all(d);
    }
    let _ = std::fs::write(path, input);
}

fn fxhash(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3)
    })
}

fn now_ms() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(1, |d| d.as_millis() as u64)
}

fn main() -> std::process::ExitCode {
    let a = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("{e}");
            return std::process::ExitCode::from(2);
        }
    };
    if let Some(kept) = &a.replay {
        let r = replay(kept, &a);
        let _ = std::fs::remove_dir_all(&a.work);
        return match r {
            Ok(()) => std::process::ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("pdt-fuzz: {e}");
                std::process::ExitCode::from(2)
            }
        };
    }
    let all = targets();
    let chosen: Vec<&Target> = if a.targets.iter().any(|t| t == "all") {
        all.iter().collect()
    } else {
        match a
            .targets
            .iter()
            .map(|n| all.iter().find(|t| t.name == n).ok_or(n))
            .collect::<Result<Vec<_>, _>>()
        {
            Ok(t) => t,
            Err(n) => {
                eprintln!("unknown target {n}\n{USAGE}");
                return std::process::ExitCode::from(2);
            }
        }
    };
    // Readers print their errors as the CLI would; a fuzz run wants only its own lines.
    std::panic::set_hook(Box::new(|_| {}));
    let heartbeat = Arc::new(AtomicU64::new(0));
    let watch = Arc::clone(&heartbeat);
    std::thread::spawn(move || {
        loop {
            std::thread::sleep(Duration::from_millis(200));
            let started = watch.load(Ordering::Relaxed);
            if started != 0 && now_ms().saturating_sub(started) > HANG_LIMIT.as_millis() as u64 {
                let input = CURRENT.lock().ok().and_then(|g| g.clone());
                eprintln!(
                    "pdt-fuzz: FAIL: an input ran past {} s (input: {})",
                    HANG_LIMIT.as_secs(),
                    input.map_or("?".into(), |p| p.display().to_string())
                );
                std::process::exit(1);
            }
        }
    });
    let mut failed = false;
    for t in chosen {
        match fuzz(t, &a, &heartbeat) {
            Ok(tally) => {
                eprintln!(
                    "pdt-fuzz: {:<10} {:>7} inputs from {} seeds in {:.0} s: {} failures",
                    tally.name,
                    tally.execs,
                    tally.seeds,
                    a.seconds,
                    tally.failures.len()
                );
                for f in &tally.failures {
                    eprintln!("pdt-fuzz: FAIL: {}: {f}", tally.name);
                }
                failed |= !tally.failures.is_empty();
            }
            Err(e) => {
                eprintln!("pdt-fuzz: {}: {e}", t.name);
                failed = true;
            }
        }
    }
    let _ = std::fs::remove_dir_all(&a.work);
    std::process::ExitCode::from(u8::from(failed))
}
