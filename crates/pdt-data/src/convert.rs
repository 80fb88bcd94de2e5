//! `convert` (D4RL HDF5 -> a directory of MCAP shards) and `export` (back to D4RL HDF5).
//! Outputs are written under a temporary name beside the target and renamed when complete,
//! so a failure at any point leaves nothing behind and an existing output untouched.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use crate::Cancel;
use crate::Progress;
use crate::d4rl::{SourceFile, WriteOptions, read_d4rl, write_d4rl};
use crate::dataset::{Dataset, content_sha256_of, metadata_bytes};
use crate::durable;
use crate::env::EnvId;
use crate::error::{DataError, Result};
use crate::kitchen::{KitchenReward, relabel};
use crate::manifest::{
    FORMAT, FORMAT_VERSION, InfoSpec, MANIFEST, Manifest, ReturnStats, ShardEntry,
};
use crate::shard::{ShardHeader, encode_trajectories, split_trajectories, write_shard};

/// [`ConvertOptions::shard_bytes`]'s default: 64 MiB.
pub const DEFAULT_SHARD_MIB: u64 = 64;

/// Options of [`convert`].
#[derive(Clone, Debug)]
pub struct ConvertOptions {
    pub env: EnvId,
    /// Replace an existing output.
    pub force: bool,
    /// Start a new shard once a shard's messages reach this many bytes (uncompressed).
    pub shard_bytes: u64,
    /// Once set, the work ends with [`DataError::Interrupted`] and leaves no output behind.
    pub cancel: Cancel,
    /// A kitchen dataset's reward labels (default: the paper's order); other envs take none.
    pub kitchen_reward: Option<KitchenReward>,
}

impl ConvertOptions {
    pub fn new(env: EnvId) -> Self {
        ConvertOptions {
            env,
            force: false,
            shard_bytes: DEFAULT_SHARD_MIB << 20,
            cancel: Cancel::default(),
            kitchen_reward: None,
        }
    }
}

/// What `convert` did, for its summary.
#[derive(Clone, Debug)]
pub struct ConvertReport {
    pub manifest: Manifest,
    pub source_bytes: u64,
    pub output_bytes: u64,
    /// Top-level keys of the source that pdt does not keep.
    pub ignored_keys: Vec<String>,
    pub metadata_arrays: usize,
}

impl ConvertReport {
    /// What `pdt convert --json` prints and `pdt.convert` returns: the paths, sizes and time,
    /// then the dataset's [`Manifest::summary`].
    pub fn to_json(&self, input: &Path, output: &Path, seconds: f64) -> serde_json::Value {
        let mut v = serde_json::json!({
            "input": input,
            "output": output,
            "seconds": seconds,
            "source_bytes": self.source_bytes,
            "output_bytes": self.output_bytes,
            "ignored_keys": self.ignored_keys,
        });
        if let (Some(o), Ok(serde_json::Value::Object(m))) = (
            v.as_object_mut(),
            serde_json::to_value(self.manifest.summary()),
        ) {
            o.extend(m);
        }
        v
    }
}

/// The env of the D4RL file or Minari dataset `input`: `env` when given, else the Minari
/// dataset's `env_spec`, else guessed from the file name ([`EnvId::guess_from_file_name`]).
pub fn env_for(input: &Path, env: Option<EnvId>) -> Result<EnvId> {
    if let Some(env) = env {
        return Ok(env);
    }
    if input.is_dir() {
        let data = crate::minari::minari_data_dir(input).ok_or_else(|| DataError::Minari {
            path: input.to_path_buf(),
            detail: "no data/metadata.json or data/main_data.hdf5".into(),
        })?;
        return Ok(crate::minari::read_minari_info(&data)?.env);
    }
    let name = input
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    // Then the file's own `metadata/env` (pdt collect writes the gymnasium id there).
    EnvId::guess_from_file_name(&name)
        .or_else(|| crate::d4rl::metadata_env(input))
        .ok_or(DataError::EnvNotGuessed { name })
}

/// A D4RL HDF5 file, or a Minari dataset's directory.
fn read_source(input: &Path) -> Result<SourceFile> {
    if input.is_dir() {
        return Ok(crate::minari::read_minari(input)?.0);
    }
    read_d4rl(input)
}

/// Converts a D4RL HDF5 file or a Minari dataset into a pdt dataset directory at `out`.
pub fn convert(
    input: &Path,
    out: &Path,
    opts: &ConvertOptions,
    progress: &dyn Progress,
) -> Result<ConvertReport> {
    refuse_existing(out, opts.force)?;
    progress.stage("reading HDF5", 1);
    let SourceFile {
        mut data,
        sha256,
        bytes,
    } = read_source(input)?;
    progress.advance(1);
    check_cancelled(&opts.cancel, out)?;

    let spans = split_trajectories(&data.steps.terminals, &data.steps.timeouts);
    let kitchen_reward = match (opts.env, opts.kitchen_reward) {
        (EnvId::Kitchen, rule) => Some(rule.unwrap_or_default()),
        (_, None) => None,
        (env, Some(_)) => return Err(DataError::NotKitchen { env }),
    };
    if let Some(rule) = kitchen_reward {
        // The labels are the dataset's rewards from here on; the manifest names the rule.
        let s = &data.steps;
        data.rewards = relabel(
            &s.observations,
            s.next_observations.as_deref(),
            s.obs_dim,
            &spans,
            rule,
        );
    }
    let steps = &data.steps;
    let attachment = metadata_bytes(&data.metadata);
    let returns: Vec<f64> = spans
        .iter()
        .map(|s| data.rewards[s.range()].iter().map(|&r| f64::from(r)).sum())
        .collect();
    let (state_mean, state_std) = mean_std(&steps.observations, steps.obs_dim);
    let source_file = input
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut manifest = Manifest {
        format: FORMAT.into(),
        format_version: FORMAT_VERSION,
        env: opts.env,
        source_file,
        source_sha256: sha256,
        // Known once every message is encoded (below).
        content_sha256: String::new(),
        obs_dim: steps.obs_dim,
        act_dim: steps.act_dim,
        n_trajectories: spans.len(),
        n_transitions: steps.len(),
        truncated_trajectories: spans.iter().filter(|s| s.truncated).count(),
        max_trajectory_length: spans.iter().map(|s| s.len).max().unwrap_or(0),
        has_next_observations: steps.next_observations.is_some(),
        infos: steps
            .infos
            .iter()
            .map(|i| InfoSpec {
                name: i.name.clone(),
                dtype: i.values.dtype(),
                shape: i.step_shape.clone(),
            })
            .collect(),
        metadata_keys: data.metadata.keys().cloned().collect(),
        returns: ReturnStats {
            min: returns.iter().copied().fold(f64::INFINITY, f64::min),
            mean: returns.iter().sum::<f64>() / returns.len() as f64,
            max: returns.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        },
        reference: opts.env.reference(),
        state_mean,
        state_std,
        trajectory_lengths: spans.iter().map(|s| s.len).collect(),
        shards: Vec::new(),
        kitchen_reward,
    };

    let staging = Staging::new(out, opts.force)?;
    std::fs::create_dir(&staging.tmp).map_err(|e| staging.named(DataError::io(&staging.tmp, e)))?;
    progress.stage("writing shards", spans.len() as u64);
    // Trajectories are encoded a window at a time and written as soon as they fill a shard
    // of about `shard_bytes`, so what is in memory beyond the source's columns is a few
    // shards, whatever the dataset's size.
    let mut shards = ShardSink {
        dir: &staging.tmp,
        dataset: dataset_record(&manifest),
        attachment: &attachment,
        spans: &spans,
        entries: Vec::new(),
        ready: Vec::new(),
        pending: Vec::new(),
        pending_bytes: 0,
        first: 0,
        content: Sha256::new(),
    };
    let in_flight = crate::shard::shards_in_flight();
    // Each shard is compressed, written and flushed to disk on the pool as soon as it is cut,
    // while the trajectories after it are encoded: the flush, the disk's share of a durable
    // output (crate::durable), overlaps the work instead of following it. At most `in_flight`
    // shards are being written at once, which bounds the memory.
    let (done_tx, done_rx) = std::sync::mpsc::channel();
    rayon::in_place_scope(|scope| -> Result<()> {
        let mut writing = Writing {
            results: &done_rx,
            outstanding: 0,
        };
        let spawn = |shards: &mut ShardSink, writing: &mut Writing| -> Result<()> {
            for (i, messages) in std::mem::take(&mut shards.ready) {
                writing.wait_below(in_flight, &mut shards.entries)?;
                let job = shards.job(i);
                let tx = done_tx.clone();
                scope.spawn(move |_| {
                    let _ = tx.send(job.write(messages));
                });
                writing.outstanding += 1;
            }
            Ok(())
        };
        for window in spans.chunks(in_flight * ENCODE_WINDOW) {
            let messages = encode_trajectories(steps, &data.rewards, window);
            check_cancelled(&opts.cancel, out)?;
            for m in messages {
                shards.push(m, opts.shard_bytes);
            }
            spawn(&mut shards, &mut writing)?;
            progress.advance(window.len() as u64);
        }
        shards.finish();
        spawn(&mut shards, &mut writing)?;
        writing.wait_below(1, &mut shards.entries)
    })
    .map_err(|e| staging.named(e))?;
    manifest.content_sha256 = content_sha256_of(shards.content, &attachment);
    manifest.shards = shards.entries;
    let output_bytes = manifest.shards.iter().map(|s| s.bytes).sum();
    let manifest_path = staging.tmp.join(MANIFEST);
    std::fs::write(&manifest_path, manifest.to_json())
        .map_err(|e| staging.named(DataError::io(&manifest_path, e)))?;
    check_cancelled(&opts.cancel, out)?;
    staging.commit()?;

    Ok(ConvertReport {
        source_bytes: bytes,
        output_bytes,
        ignored_keys: data.ignored_keys.clone(),
        metadata_arrays: crate::values::count_meta_arrays(&data.metadata),
        manifest,
    })
}

/// Trajectories encoded per window, per shard in flight.
const ENCODE_WINDOW: usize = 64;

/// Where encoded trajectories go: cut into shards of about `shard_bytes` in order, and
/// written a few shards at a time.
struct ShardSink<'a> {
    dir: &'a Path,
    dataset: BTreeMap<String, String>,
    attachment: &'a [u8],
    spans: &'a [crate::shard::Span],
    /// The shards cut so far, written or not.
    entries: Vec<ShardEntry>,
    /// Cut shards not yet written: their index in `entries` and messages.
    ready: Vec<(usize, Vec<Vec<u8>>)>,
    /// Messages of the shard being filled, from trajectory `first` on.
    pending: Vec<Vec<u8>>,
    pending_bytes: u64,
    first: usize,
    /// The dataset's content hash, over every message in order.
    content: Sha256,
}

impl ShardSink<'_> {
    fn push(&mut self, message: Vec<u8>, shard_bytes: u64) {
        self.content.update(&message);
        self.pending_bytes += message.len() as u64;
        self.pending.push(message);
        if self.pending_bytes >= shard_bytes {
            self.cut();
        }
    }

    fn cut(&mut self) {
        let messages = std::mem::take(&mut self.pending);
        let range = self.first..self.first + messages.len();
        let i = self.entries.len();
        self.entries.push(ShardEntry {
            file: format!("shard-{i:05}.mcap"),
            first_trajectory: range.start,
            n_trajectories: range.len(),
            n_transitions: self.spans[range.clone()].iter().map(|s| s.len).sum(),
            bytes: 0,
        });
        self.ready.push((i, messages));
        self.first = range.end;
        self.pending_bytes = 0;
    }

    /// What writing cut shard `i` needs, owned, to run on the pool beside the encoding.
    fn job(&self, i: usize) -> ShardJob {
        let entry = &self.entries[i];
        ShardJob {
            index: i,
            path: self.dir.join(&entry.file),
            first_trajectory: entry.first_trajectory as u64,
            header: ShardHeader {
                dataset: self.dataset.clone(),
                shard: BTreeMap::from([
                    ("shard_index".into(), i.to_string()),
                    (
                        "first_trajectory".into(),
                        entry.first_trajectory.to_string(),
                    ),
                    ("n_trajectories".into(), entry.n_trajectories.to_string()),
                    ("n_transitions".into(), entry.n_transitions.to_string()),
                ]),
                attachment: (i == 0 && !self.attachment.is_empty())
                    .then(|| self.attachment.to_vec()),
            },
        }
    }

    /// Cuts the last shard.
    fn finish(&mut self) {
        if !self.pending.is_empty() {
            self.cut();
        }
    }
}

/// One cut shard to compress, write and flush.
struct ShardJob {
    index: usize,
    path: PathBuf,
    first_trajectory: u64,
    header: ShardHeader,
}

impl ShardJob {
    /// Writes the shard and syncs it; its index and size.
    fn write(self, messages: Vec<Vec<u8>>) -> Result<(usize, u64)> {
        let path = &self.path;
        let bytes = write_shard(&self.header, self.first_trajectory, &messages)
            .map_err(|e| DataError::io(path, std::io::Error::other(e.to_string())))?;
        drop(messages);
        std::fs::write(path, &bytes).map_err(|e| DataError::io(path, e))?;
        durable::sync_file(path)?;
        Ok((self.index, bytes.len() as u64))
    }
}

/// The shards being written on the pool: how many, and where their results arrive.
struct Writing<'a> {
    results: &'a std::sync::mpsc::Receiver<Result<(usize, u64)>>,
    outstanding: usize,
}

impl Writing<'_> {
    /// Waits until fewer than `limit` shards are being written, recording each finished one's
    /// size; the first failed write's error. The wait runs the pool's queued work meanwhile
    /// (a one-thread pool writes its shards here), so it never blocks a worker the writes need.
    fn wait_below(&mut self, limit: usize, entries: &mut [ShardEntry]) -> Result<()> {
        while self.outstanding >= limit {
            if let Ok(done) = self.results.try_recv() {
                self.apply(done, entries)?;
            } else if rayon::yield_now() != Some(rayon::Yield::Executed) {
                // Another worker is writing (or there is no pool at all): wait for it.
                let wait = std::time::Duration::from_millis(1);
                if let Ok(done) = self.results.recv_timeout(wait) {
                    self.apply(done, entries)?;
                }
            }
        }
        Ok(())
    }

    fn apply(&mut self, done: Result<(usize, u64)>, entries: &mut [ShardEntry]) -> Result<()> {
        self.outstanding -= 1;
        let (i, size) = done?;
        entries[i].bytes = size;
        Ok(())
    }
}

/// The `pdt.dataset` metadata record every shard carries.
fn dataset_record(m: &Manifest) -> BTreeMap<String, String> {
    let json = |v: &[f32]| serde_json::to_string(v).unwrap_or_default();
    BTreeMap::from([
        ("format_version".into(), m.format_version.to_string()),
        ("env".into(), m.env.to_string()),
        ("source_file".into(), m.source_file.clone()),
        ("source_sha256".into(), m.source_sha256.clone()),
        ("obs_dim".into(), m.obs_dim.to_string()),
        ("act_dim".into(), m.act_dim.to_string()),
        ("n_trajectories".into(), m.n_trajectories.to_string()),
        ("n_transitions".into(), m.n_transitions.to_string()),
        ("ref_min".into(), m.reference.min.to_string()),
        ("ref_max".into(), m.reference.max.to_string()),
        ("state_mean".into(), json(&m.state_mean)),
        ("state_std".into(), json(&m.state_std)),
    ])
}

/// Per-column mean and population std of a `[n, dim]` matrix, accumulated in f64.
fn mean_std(x: &[f32], dim: usize) -> (Vec<f32>, Vec<f32>) {
    let n = (x.len() / dim.max(1)).max(1) as f64;
    let mut sum = vec![0.0f64; dim];
    for row in x.chunks_exact(dim) {
        for (s, &v) in sum.iter_mut().zip(row) {
            *s += f64::from(v);
        }
    }
    let mean: Vec<f64> = sum.iter().map(|s| s / n).collect();
    let mut sq = vec![0.0f64; dim];
    for row in x.chunks_exact(dim) {
        for ((s, &v), m) in sq.iter_mut().zip(row).zip(&mean) {
            let d = f64::from(v) - m;
            *s += d * d;
        }
    }
    (
        mean.iter().map(|&m| m as f32).collect(),
        sq.iter().map(|&s| (s / n).sqrt() as f32).collect(),
    )
}

/// Options of [`export`].
#[derive(Clone, Debug, Default)]
pub struct ExportOptions {
    pub force: bool,
    pub hdf5: WriteOptions,
    /// As [`ConvertOptions::cancel`].
    pub cancel: Cancel,
}

/// Writes a pdt dataset back to a D4RL HDF5 file.
pub fn export(dir: &Path, out: &Path, opts: ExportOptions, progress: &dyn Progress) -> Result<u64> {
    refuse_existing(out, opts.force)?;
    progress.stage("reading dataset", 1);
    let dataset = Dataset::open(dir)?;
    progress.advance(1);
    check_cancelled(&opts.cancel, out)?;
    progress.stage("writing HDF5", 1);
    let staging = Staging::new(out, opts.force)?;
    write_d4rl(&staging.tmp, &dataset.to_d4rl(), opts.hdf5).map_err(|e| staging.named(e))?;
    let size = std::fs::metadata(&staging.tmp)
        .map_err(|e| DataError::io(&staging.tmp, e))?
        .len();
    staging.commit()?;
    progress.advance(1);
    Ok(size)
}

/// Writes a pdt dataset as the Minari dataset `dataset_id` (default `pdt/<env>/<dir name>-v0`)
/// under `root` (so `MINARI_DATASETS_PATH=root` and `minari.load_dataset(id)` read it), for
/// gymnasium's `-v{gym_version}` env; refuses an existing one unless `force`. Returns the
/// dataset's directory and its id.
pub fn export_minari(
    dir: &Path,
    root: &Path,
    dataset_id: Option<&str>,
    gym_version: u32,
    force: bool,
) -> Result<(PathBuf, String)> {
    let dataset = Dataset::open(dir)?;
    let m = dataset.manifest();
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "dataset".into());
    let id = dataset_id.map_or_else(|| format!("pdt/{}/{name}-v0", m.env.name()), str::to_string);
    refuse_existing(&root.join(&id), force)?;
    let reference = (m.reference.min, m.reference.max);
    let written =
        crate::minari::write_minari(root, &id, m.env, gym_version, &dataset.to_d4rl(), reference)?;
    Ok((written, id))
}

/// Writes a D4RL HDF5 file under a temporary name, renamed into place when complete; a file
/// another process put at `path` meanwhile is replaced only if `replace`.
pub fn write_d4rl_atomic(
    path: &Path,
    data: &crate::D4rlFile,
    opts: crate::WriteOptions,
    replace: bool,
) -> Result<()> {
    let staging = Staging::new(path, replace)?;
    crate::write_d4rl(&staging.tmp, data, opts).map_err(|e| staging.named(e))?;
    staging.commit()
}

/// Writes `bytes` to `path` under a temporary sibling name, renamed into place when complete
/// (what every pdt output does; used for checkpoints too).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let staging = Staging::new(path, true)?;
    // Named by the output the user asked for, not the temporary name it never sees.
    std::fs::write(&staging.tmp, bytes)
        .map_err(|e| staging.named(DataError::io(&staging.tmp, e)))?;
    staging.commit()
}

/// Outputs that belong together (a report's tables and figures): written into [`dir`], a
/// temporary directory inside `dest`, and moved into `dest` only once every one is written, so
/// a failure part-way (a full disk) leaves every earlier output as it was, and nothing behind.
///
/// [`dir`]: OutputGroup::dir
pub struct OutputGroup {
    staging: Staging,
    dest: PathBuf,
}

impl OutputGroup {
    /// A group of outputs for `dest`; `name` names its temporary directory
    /// (`dest/.NAME.pdt-tmp-PID`, swept once its process is gone).
    pub fn new(dest: &Path, name: &str) -> Result<OutputGroup> {
        let staging = Staging::new(&dest.join(name), true)?;
        std::fs::create_dir(&staging.tmp).map_err(|e| DataError::io(dest, e))?;
        Ok(OutputGroup {
            staging,
            dest: dest.to_path_buf(),
        })
    }

    /// Where the group's outputs are written, under the names they will have in `dest`.
    pub fn dir(&self) -> &Path {
        &self.staging.tmp
    }

    /// `path` (inside [`OutputGroup::dir`]) as the user will know it: inside `dest`.
    pub fn named(&self, path: &Path) -> PathBuf {
        match path.strip_prefix(&self.staging.tmp) {
            Ok(rest) => self.dest.join(rest),
            Err(_) => path.to_path_buf(),
        }
    }

    /// Moves every output into `dest`, each replacing what is there: a file in one rename, a
    /// directory as [`write_atomic`]'s outputs are (the old one set aside, then removed).
    pub fn commit(self) -> Result<()> {
        let entries = std::fs::read_dir(&self.staging.tmp)
            .map_err(|e| DataError::io(&self.dest, e))?
            .collect::<std::io::Result<Vec<_>>>()
            .map_err(|e| DataError::io(&self.dest, e))?;
        for entry in entries {
            let target = self.dest.join(entry.file_name());
            let part = Staging::new(&target, true)?;
            std::fs::rename(entry.path(), &part.tmp).map_err(|e| DataError::io(&target, e))?;
            part.commit()?;
        }
        // The staging directory is empty now; dropping it removes it.
        Ok(())
    }
}

/// The file at `path` (created if need be), locked for this process until it is dropped; `None`
/// when another process holds it. How a run or a build keeps a second writer out.
pub fn lock_file(path: &Path) -> Result<Option<std::fs::File>> {
    let file = std::fs::File::create(path).map_err(|e| DataError::io(path, e))?;
    match file.try_lock() {
        Ok(()) => Ok(Some(file)),
        Err(std::fs::TryLockError::WouldBlock) => Ok(None),
        Err(std::fs::TryLockError::Error(e)) => Err(DataError::io(path, e)),
    }
}

/// Ends the work early when the user asked to stop; the staging directory, if any, goes too.
fn check_cancelled(cancel: &Cancel, out: &Path) -> Result<()> {
    if cancel.is_cancelled() {
        return Err(DataError::Interrupted {
            path: out.to_path_buf(),
        });
    }
    Ok(())
}

fn refuse_existing(out: &Path, force: bool) -> Result<()> {
    if out.exists() && !force {
        return Err(DataError::OutputExists {
            path: out.to_path_buf(),
        });
    }
    Ok(())
}

/// A temporary sibling of the output (`.NAME.pdt-tmp-PID`); removed on drop unless committed.
///
/// A process killed outright (SIGKILL, a lost machine) cannot drop it: the next writer of the
/// same output sweeps such leftovers away, and puts back an output that a kill caught between
/// the two renames of a replacement.
struct Staging {
    tmp: PathBuf,
    target: PathBuf,
    /// Whether an output found at the target when committing may be replaced (`--force`, or a
    /// checkpoint that grows); without it another writer that finished first wins.
    replace: bool,
    committed: bool,
}

const TMP_MARK: &str = ".pdt-tmp-";

impl Staging {
    fn new(target: &Path, replace: bool) -> Result<Staging> {
        let name = target
            .file_name()
            .ok_or_else(|| {
                DataError::io(
                    target,
                    std::io::Error::other("output path has no file name"),
                )
            })?
            .to_string_lossy()
            .into_owned();
        let parent = durable::parent_of(target).to_path_buf();
        if !parent.is_dir() {
            return Err(DataError::io(
                &parent,
                std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "output directory does not exist",
                ),
            ));
        }
        sweep_stale(&parent, &name, target);
        Ok(Staging {
            tmp: parent.join(format!(".{name}{TMP_MARK}{}", std::process::id())),
            target: target.to_path_buf(),
            replace,
            committed: false,
        })
    }

    /// Moves the finished output into place. A file replaces an existing one in one rename
    /// (never a moment without it: checkpoints are rewritten this way all run long); a directory
    /// needs two, the old one moved aside first.
    fn commit(mut self) -> Result<()> {
        // Synced before it is named, and its directory after (crate::durable): a power cut
        // never leaves the name on a torn output.
        if self.tmp.is_dir() {
            self.commit_dir()?;
        } else if self.replace {
            durable::place(&self.tmp, &self.target).map_err(|e| self.named(e))?;
        } else {
            durable::sync_file(&self.tmp).map_err(|e| self.named(e))?;
            // A hard link never replaces: a writer that finished first keeps its output.
            match std::fs::hard_link(&self.tmp, &self.target) {
                Ok(()) => remove_any(&self.tmp),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    return Err(self.taken());
                }
                // A filesystem without hard links.
                Err(_) if !self.target.exists() => std::fs::rename(&self.tmp, &self.target)
                    .map_err(|e| DataError::io(&self.target, e))?,
                Err(_) => return Err(self.taken()),
            }
            durable::sync_dir(durable::parent_of(&self.target))?;
        }
        self.committed = true;
        Ok(())
    }

    fn commit_dir(&self) -> Result<()> {
        let replacing = self.target.exists();
        if replacing && !self.replace {
            return Err(self.taken());
        }
        durable::sync_tree(&self.tmp).map_err(|e| self.named(e))?;
        let mut old = self.tmp.clone().into_os_string();
        old.push(".old");
        let old = PathBuf::from(old);
        if replacing {
            std::fs::rename(&self.target, &old).map_err(|e| DataError::io(&self.target, e))?;
        }
        if let Err(e) = std::fs::rename(&self.tmp, &self.target) {
            if replacing {
                let _ = std::fs::rename(&old, &self.target);
            }
            // Another writer's directory landed between the check above and this rename
            // (rename refuses a non-empty directory): that writer won.
            let landed = matches!(
                e.kind(),
                std::io::ErrorKind::DirectoryNotEmpty | std::io::ErrorKind::AlreadyExists
            );
            if landed && !replacing {
                return Err(self.taken());
            }
            return Err(DataError::io(&self.target, e));
        }
        durable::sync_dir(durable::parent_of(&self.target))?;
        if replacing {
            remove_any(&old);
        }
        Ok(())
    }

    /// An error about the temporary output, told of the output the user named (the temporary
    /// name is gone by the time they read it).
    fn named(&self, e: DataError) -> DataError {
        let rename = |path: PathBuf| match path.strip_prefix(&self.tmp) {
            Ok(rest) if rest.as_os_str().is_empty() => self.target.clone(),
            Ok(rest) => self.target.join(rest),
            Err(_) => path,
        };
        match e {
            DataError::Io { path, err } => DataError::Io {
                path: rename(path),
                err,
            },
            DataError::Hdf5Write { path, detail } => DataError::Hdf5Write {
                path: rename(path),
                detail,
            },
            e => e,
        }
    }

    /// Another process wrote the output while this one worked.
    fn taken(&self) -> DataError {
        DataError::OutputExists {
            path: self.target.clone(),
        }
    }
}

/// Removes the temporary outputs of `name` that dead processes left in `parent`; a replaced
/// output (`*.old`) whose replacement never arrived goes back in place.
fn sweep_stale(parent: &Path, name: &str, target: &Path) {
    let prefix = format!(".{name}{TMP_MARK}");
    let Ok(entries) = std::fs::read_dir(parent) else {
        return;
    };
    for entry in entries.flatten() {
        let file = entry.file_name().to_string_lossy().into_owned();
        let Some(rest) = file.strip_prefix(&prefix) else {
            continue;
        };
        let (pid, old) = match rest.strip_suffix(".old") {
            Some(pid) => (pid, true),
            None => (rest, false),
        };
        let Ok(pid) = pid.parse::<u32>() else {
            continue;
        };
        if pid == std::process::id() || process_alive(pid) {
            continue;
        }
        let path = entry.path();
        if old && !target.exists() {
            let _ = durable::place(&path, target);
        } else {
            remove_any(&path);
        }
    }
}

/// Whether process `pid` still runs. Where that cannot be known (no `/proc`), every process is
/// taken to be alive, so a leftover stays rather than a live writer's work going.
fn process_alive(pid: u32) -> bool {
    let proc = Path::new("/proc");
    !proc.join("self").exists() || proc.join(pid.to_string()).exists()
}

fn remove_any(path: &Path) {
    let _ = if path.is_dir() {
        std::fs::remove_dir_all(path)
    } else {
        std::fs::remove_file(path)
    };
}

impl Drop for Staging {
    fn drop(&mut self) {
        if !self.committed {
            remove_any(&self.tmp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shard::Span;

    /// The pid of a process that has ended.
    fn dead_pid() -> u32 {
        let mut child = std::process::Command::new("true").spawn().unwrap();
        child.wait().unwrap();
        child.id()
    }

    #[test]
    fn a_rewritten_file_is_replaced_in_one_rename_and_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("ckpt.mpk");
        write_atomic(&out, b"first").unwrap();
        write_atomic(&out, b"second").unwrap();
        assert_eq!(std::fs::read(&out).unwrap(), b"second");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }

    #[test]
    fn leftovers_of_dead_writers_are_swept_and_a_half_replaced_output_restored() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("data");
        let dead = dead_pid();
        let stale_dir = dir.path().join(format!(".data{TMP_MARK}{dead}"));
        std::fs::create_dir(&stale_dir).unwrap();
        std::fs::write(stale_dir.join("shard-00000.mcap"), b"partial").unwrap();
        // Killed between the two renames of a replacement: the old output waits aside.
        let aside = dir.path().join(format!(".data{TMP_MARK}{dead}.old"));
        std::fs::create_dir(&aside).unwrap();
        std::fs::write(aside.join("manifest.json"), b"{}").unwrap();
        // A live writer's work (this process's parent's pid is alive) stays.
        let live = dir.path().join(format!(
            ".data{TMP_MARK}{}",
            std::os::unix::process::parent_id()
        ));
        std::fs::write(&live, b"busy").unwrap();
        // Another output's temporaries are not this one's business.
        let other = dir.path().join(format!(".database{TMP_MARK}{dead}"));
        std::fs::write(&other, b"x").unwrap();

        let staging = Staging::new(&out, false).unwrap();
        assert!(!stale_dir.exists());
        assert!(!aside.exists());
        assert_eq!(std::fs::read(out.join("manifest.json")).unwrap(), b"{}");
        assert!(live.exists() && other.exists());
        drop(staging);
    }

    #[test]
    fn without_replace_the_writer_that_finished_first_wins() {
        let dir = tempfile::tempdir().unwrap();
        for is_dir in [false, true] {
            let out = dir.path().join(format!("out-{is_dir}"));
            let staging = Staging::new(&out, false).unwrap();
            if is_dir {
                std::fs::create_dir(&staging.tmp).unwrap();
                std::fs::create_dir(&out).unwrap();
                std::fs::write(out.join("manifest.json"), b"first").unwrap();
            } else {
                std::fs::write(&staging.tmp, b"second").unwrap();
                std::fs::write(&out, b"first").unwrap();
            }
            let err = staging.commit().unwrap_err();
            assert!(matches!(err, DataError::OutputExists { .. }), "{err}");
            let first = if is_dir {
                out.join("manifest.json")
            } else {
                out.clone()
            };
            assert_eq!(std::fs::read(first).unwrap(), b"first");
        }
        // Nothing but the two winners.
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 2);
    }

    #[test]
    fn mean_std_is_per_column_and_population() {
        let x = [1.0, 10.0, 3.0, 10.0];
        let (m, s) = mean_std(&x, 2);
        assert_eq!(m, vec![2.0, 10.0]);
        assert_eq!(s, vec![1.0, 0.0]);
    }

    #[test]
    fn spans_are_what_shards_group() {
        let spans = split_trajectories(&[false, true, false], &[false, false, false]);
        assert_eq!(
            spans,
            vec![
                Span {
                    start: 0,
                    len: 2,
                    truncated: false
                },
                Span {
                    start: 2,
                    len: 1,
                    truncated: true
                }
            ]
        );
    }
}
