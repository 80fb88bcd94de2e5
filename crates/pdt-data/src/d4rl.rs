//! Reading and writing the D4RL HDF5 layout (SPEC.md §4) through the pure-Rust `hdf5-pure`
//! crate: `observations`, `actions`, `rewards`, `terminals`, `timeouts`, `next_observations`,
//! `infos/*` and the `metadata/*` tree.
//!
//! Reading validates everything a trainer would otherwise trip over later: required keys,
//! shapes, equal lengths, and finite values (the first bad index is named).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use hdf5_pure as h5;
use rayon::prelude::*;
use sha2::{Digest, Sha256};

use crate::EnvId;
use crate::error::{DataError, Result};
use crate::values::{InfoColumn, MetaArray, MetaNode, Values, each_values};

/// The per-step columns every trajectory has, without rewards. Keeping rewards out of this
/// struct is what lets [`crate::RewardFreeDataset`] exist without them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Steps {
    pub obs_dim: usize,
    pub act_dim: usize,
    /// `[n, obs_dim]`, row-major.
    pub observations: Vec<f32>,
    /// `[n, act_dim]`.
    pub actions: Vec<f32>,
    pub terminals: Vec<bool>,
    pub timeouts: Vec<bool>,
    /// `[n, obs_dim]` when the source had them.
    pub next_observations: Option<Vec<f32>>,
    pub infos: Vec<InfoColumn>,
}

impl Steps {
    /// Number of steps.
    pub fn len(&self) -> usize {
        self.terminals.len()
    }

    pub fn is_empty(&self) -> bool {
        self.terminals.is_empty()
    }
}

/// Everything pdt keeps of a D4RL file.
#[derive(Clone, Debug, PartialEq)]
pub struct D4rlFile {
    pub steps: Steps,
    /// `[n]`.
    pub rewards: Vec<f32>,
    /// The `metadata/*` tree, verbatim.
    pub metadata: BTreeMap<String, MetaNode>,
    /// Top-level keys pdt does not know and did not keep.
    pub ignored_keys: Vec<String>,
}

/// A file read from disk, with the sha256 of its bytes.
pub struct SourceFile {
    pub data: D4rlFile,
    pub sha256: String,
    pub bytes: u64,
}

const REQUIRED: [&str; 4] = ["observations", "actions", "rewards", "terminals"];
const KNOWN: [&str; 6] = [
    "observations",
    "actions",
    "rewards",
    "terminals",
    "timeouts",
    "next_observations",
];

/// Reads and validates a D4RL HDF5 file.
///
/// The file is read where it lies (HDF5 streaming reads), not loaded whole: what stays in
/// memory is the columns pdt keeps, so a 10M-transition file needs about its own size once,
/// not three times (the bytes, the parser's copy, the columns).
pub fn read_d4rl(path: &Path) -> Result<SourceFile> {
    let n_bytes = std::fs::metadata(path)
        .map_err(|e| DataError::io(path, e))?
        .len();
    let file = open_hdf5(path)?;
    // Hash on one core while the others parse: both read the file, from the page cache.
    let (sha256, data) = rayon::join(
        || sha256_files(&[path]),
        || {
            Reader {
                path,
                file: &file,
                file_bytes: n_bytes,
            }
            .read()
        },
    );
    Ok(SourceFile {
        data: data?,
        sha256: sha256?,
        bytes: n_bytes,
    })
}

/// How far into a file the HDF5 signature is looked for: it sits at 0 or after a user block
/// of 512, 1024, ... bytes, and user blocks beyond half a megabyte are unheard of.
const SIGNATURE_SEARCH: u64 = 1 << 20;

/// The first `most` bytes of a file (all of it when shorter).
fn prefix(path: &Path, most: u64) -> Result<Vec<u8>> {
    use std::io::Read;
    let file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut buf = Vec::new();
    file.take(most)
        .read_to_end(&mut buf)
        .map_err(|e| DataError::io(path, e))?;
    Ok(buf)
}

/// The sha256 of the files' bytes one after the other, read in pieces.
pub(crate) fn sha256_files(paths: &[&Path]) -> Result<String> {
    use std::io::Read;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    for &path in paths {
        let mut file = std::fs::File::open(path).map_err(|e| DataError::io(path, e))?;
        loop {
            match file.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => h.update(&buf[..n]),
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(DataError::io(path, e)),
            }
        }
    }
    Ok(hex(&h.finalize()))
}

/// Opens an HDF5 file for streaming reads (nothing read whole), after checking that it is one.
pub(crate) fn open_hdf5(path: &Path) -> Result<h5::File> {
    if !h5::is_hdf5_bytes(&prefix(path, SIGNATURE_SEARCH)?) {
        return Err(DataError::NotHdf5 {
            path: path.to_path_buf(),
        });
    }
    h5::File::open_streaming(path).map_err(|e| h5_err(path, e))
}

/// The env a D4RL file's `metadata/env` names (`Hopper-v4`, `FrankaKitchen-v1`: what
/// `pdt collect` writes), read without the rest of the file; `None` where it has none.
pub(crate) fn metadata_env(path: &Path) -> Option<EnvId> {
    let file = open_hdf5(path).ok()?;
    let names = file.dataset("metadata/env").ok()?.read_string().ok()?;
    EnvId::guess_from_file_name(names.first()?)
}

/// Lower-case hex of a digest (how pdt prints every sha256).
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

pub(crate) fn h5_err(path: &Path, e: h5::Error) -> DataError {
    DataError::Hdf5 {
        path: path.to_path_buf(),
        detail: e.to_string(),
    }
}

pub(crate) struct Reader<'a> {
    pub(crate) path: &'a Path,
    pub(crate) file: &'a h5::File,
    /// The file's size in bytes: what a dataset may declare is bounded by it.
    pub(crate) file_bytes: u64,
}

/// How many values a dataset may declare per byte of its file, beyond [`DECLARED_SLACK`]:
/// gzip of float data rarely reaches 10x, so a shape that claims more is corrupt. The HDF5
/// reader allocates what a shape declares before it reads, so the shape is checked first.
const DECLARED_PER_BYTE: u64 = 64;
/// Values any dataset may declare whatever the file's size (all-zero flags compress to
/// almost nothing).
const DECLARED_SLACK: u64 = 64 << 20;

/// A float matrix read from a dataset: `[rows, cols]`.
pub(crate) struct Matrix {
    pub(crate) data: Vec<f32>,
    pub(crate) cols: usize,
}

impl Reader<'_> {
    pub(crate) fn err(&self, e: h5::Error) -> DataError {
        h5_err(self.path, e)
    }

    fn read(&self) -> Result<D4rlFile> {
        let root = self.file.root();
        let datasets = root.datasets().map_err(|e| self.err(e))?;
        let groups = root.groups().map_err(|e| self.err(e))?;
        for key in REQUIRED {
            if !datasets.iter().any(|d| d == key) {
                return Err(DataError::MissingKey {
                    path: self.path.to_path_buf(),
                    key: key.to_string(),
                });
            }
        }
        let has = |k: &str| datasets.iter().any(|d| d == k);

        let obs_shape = self.shape("observations")?;
        if obs_shape.len() != 2 {
            return Err(self.shape_err("observations", obs_shape, "[N, obs_dim]"));
        }
        let n = obs_shape[0];
        if n == 0 {
            return Err(DataError::Empty {
                path: self.path.to_path_buf(),
            });
        }

        // The big arrays are independent: read them on all cores.
        let (obs, (next_obs, (actions, (rewards, (terminals, timeouts))))) = rayon::join(
            || self.matrix("observations", n, true),
            || {
                rayon::join(
                    || {
                        has("next_observations")
                            .then(|| self.matrix("next_observations", n, true))
                            .transpose()
                    },
                    || {
                        rayon::join(
                            || self.matrix("actions", n, true),
                            || {
                                rayon::join(
                                    || self.matrix("rewards", n, false),
                                    || {
                                        rayon::join(
                                            || self.flags("terminals", n),
                                            || {
                                                if has("timeouts") {
                                                    self.flags("timeouts", n)
                                                } else {
                                                    Ok(vec![false; n as usize])
                                                }
                                            },
                                        )
                                    },
                                )
                            },
                        )
                    },
                )
            },
        );
        let obs = obs?;
        let next_obs = next_obs?;
        if let Some(next) = &next_obs
            && next.cols != obs.cols
        {
            return Err(self.shape_err(
                "next_observations",
                vec![n, next.cols as u64],
                &format!("[{n}, {}] like observations", obs.cols),
            ));
        }
        let actions = actions?;

        let infos = if groups.iter().any(|g| g == "infos") {
            self.infos(n)?
        } else {
            Vec::new()
        };
        let metadata = if groups.iter().any(|g| g == "metadata") {
            let group = self.file.group("metadata").map_err(|e| self.err(e))?;
            self.meta_group(&group, "metadata")?
        } else {
            BTreeMap::new()
        };
        let mut ignored_keys: Vec<String> = datasets
            .iter()
            .filter(|d| !KNOWN.contains(&d.as_str()))
            .cloned()
            .chain(
                groups
                    .iter()
                    .filter(|g| *g != "infos" && *g != "metadata")
                    .map(|g| format!("{g}/")),
            )
            .collect();
        ignored_keys.sort();

        Ok(D4rlFile {
            steps: Steps {
                obs_dim: obs.cols,
                act_dim: actions.cols,
                observations: obs.data,
                actions: actions.data,
                terminals: terminals?,
                timeouts: timeouts?,
                next_observations: next_obs.map(|m| m.data),
                infos,
            },
            rewards: rewards?.data,
            metadata,
            ignored_keys,
        })
    }

    fn shape_err(&self, key: &str, shape: Vec<u64>, expected: &str) -> DataError {
        DataError::Shape {
            path: self.path.to_path_buf(),
            key: key.to_string(),
            shape,
            expected: expected.to_string(),
        }
    }

    fn dataset(&self, key: &str) -> Result<h5::Dataset> {
        self.file.dataset(key).map_err(|e| self.err(e))
    }

    pub(crate) fn shape(&self, key: &str) -> Result<Vec<u64>> {
        self.dataset(key)?.shape().map_err(|e| self.err(e))
    }

    /// Checks that `key` has `n` rows; returns its shape.
    fn rows(&self, key: &str, n: u64) -> Result<Vec<u64>> {
        let shape = self.shape(key)?;
        match shape.first() {
            None => Err(self.shape_err(key, shape, &format!("[{n}, ...]"))),
            Some(&rows) if rows != n => Err(DataError::LengthMismatch {
                path: self.path.to_path_buf(),
                key: key.to_string(),
                len: rows,
                expected: n,
            }),
            Some(_) => Ok(shape),
        }
    }

    /// A float array of `n` rows, stored as f32. `matrix` = the key must be 2-D (observations,
    /// actions); otherwise `[n]` or `[n, 1]` (rewards).
    pub(crate) fn matrix(&self, key: &str, n: u64, matrix: bool) -> Result<Matrix> {
        let shape = self.rows(key, n)?;
        let cols = match (matrix, shape.as_slice()) {
            (true, [_, c]) => *c as usize,
            (false, [_]) | (false, [_, 1]) => 1,
            (true, _) => return Err(self.shape_err(key, shape, &format!("[{n}, dim]"))),
            (false, _) => return Err(self.shape_err(key, shape, &format!("[{n}]"))),
        };
        let values = self.values(key, &self.dataset(key)?)?;
        let data = self.to_f32(key, values, &shape)?;
        Ok(Matrix { data, cols })
    }

    /// Floats of either width as f32, refusing NaN, infinities and f64 values that do not
    /// fit in f32.
    fn to_f32(&self, key: &str, values: Values, shape: &[u64]) -> Result<Vec<f32>> {
        let data = match values {
            Values::F32(v) => v,
            Values::F64(v) => {
                check_finite(
                    self.path,
                    key,
                    shape,
                    v.iter().map(|x| x.is_finite()),
                    |i| non_finite_name(v[i]),
                )?;
                let out: Vec<f32> = v.iter().map(|&x| x as f32).collect();
                check_finite(
                    self.path,
                    key,
                    shape,
                    out.iter().map(|x| x.is_finite()),
                    |_| "outside the float32 range".into(),
                )?;
                return Ok(out);
            }
            other => {
                return Err(DataError::UnsupportedType {
                    path: self.path.to_path_buf(),
                    key: key.to_string(),
                    dtype: format!("{} (expected a float type)", other.dtype().name()),
                });
            }
        };
        check_finite(
            self.path,
            key,
            shape,
            data.iter().map(|x| x.is_finite()),
            |i| non_finite_name(f64::from(data[i])),
        )?;
        Ok(data)
    }

    /// A flag array (`terminals`, `timeouts`): bool, integer or float, `[n]` or `[n, 1]`.
    pub(crate) fn flags(&self, key: &str, n: u64) -> Result<Vec<bool>> {
        let shape = self.rows(key, n)?;
        if !matches!(shape.as_slice(), [_] | [_, 1]) {
            return Err(self.shape_err(key, shape, &format!("[{n}]")));
        }
        let values = self.values(key, &self.dataset(key)?)?;
        if let Values::Str(_) = values {
            return Err(DataError::UnsupportedType {
                path: self.path.to_path_buf(),
                key: key.to_string(),
                dtype: "str (expected bool)".into(),
            });
        }
        let flags = each_values!(&values, v => v.iter().map(|x| *x != zero_of(x)).collect());
        Ok(flags)
    }

    /// Reads a dataset with its own element type, as many values as its shape says: a corrupt
    /// file can declare one shape and hold fewer values, and every reader above indexes by the
    /// shape.
    fn values(&self, key: &str, ds: &h5::Dataset) -> Result<Values> {
        let shape = ds.shape().map_err(|e| self.err(e))?;
        let declared = shape.iter().try_fold(1u64, |n, &d| n.checked_mul(d));
        let most = self.file_bytes.saturating_mul(DECLARED_PER_BYTE) + DECLARED_SLACK;
        if declared.is_none_or(|d| d > most) {
            return Err(DataError::Hdf5 {
                path: self.path.to_path_buf(),
                detail: format!(
                    "'{key}' declares shape {shape:?}, more values than a file of {} bytes can hold",
                    self.file_bytes
                ),
            });
        }
        self.check_chunks(key, ds)?;
        let values = self.values_as_stored(key, ds)?;
        if declared != Some(values.len() as u64) {
            return Err(DataError::Hdf5 {
                path: self.path.to_path_buf(),
                detail: format!(
                    "'{key}' declares shape {shape:?} but holds {} values",
                    values.len()
                ),
            });
        }
        Ok(values)
    }

    /// Refuses a chunked dataset whose index puts a chunk past the end of the file: the
    /// streaming reader sizes its read buffer by what the index says before it reads.
    fn check_chunks(&self, key: &str, ds: &h5::Dataset) -> Result<()> {
        // An index that cannot be enumerated cannot be read either: the read reports it.
        let Some(chunks) = ds.is_chunked().then(|| ds.chunks().ok()).flatten() else {
            return Ok(());
        };
        let outside = chunks.iter().find(|c| {
            c.address
                .checked_add(c.storage_size)
                .is_none_or(|end| end > self.file_bytes)
        });
        match outside {
            None => Ok(()),
            Some(c) => Err(DataError::Hdf5 {
                path: self.path.to_path_buf(),
                detail: format!(
                    "'{key}' has a chunk of {} bytes at byte {}, past the end of the file ({} bytes)",
                    c.storage_size, c.address, self.file_bytes
                ),
            }),
        }
    }

    fn values_as_stored(&self, key: &str, ds: &h5::Dataset) -> Result<Values> {
        let dtype = ds.dtype().map_err(|e| self.err(e))?;
        let e = |e| self.err(e);
        Ok(match dtype {
            h5::DType::F32 => Values::F32(ds.read_f32().map_err(e)?),
            h5::DType::F64 => Values::F64(ds.read_f64().map_err(e)?),
            h5::DType::I8 => Values::I8(ds.read_i8().map_err(e)?),
            h5::DType::I16 => Values::I16(ds.read_i16().map_err(e)?),
            h5::DType::I32 => Values::I32(ds.read_i32().map_err(e)?),
            h5::DType::I64 => Values::I64(ds.read_i64().map_err(e)?),
            h5::DType::U8 => Values::U8(ds.read_u8().map_err(e)?),
            h5::DType::U16 => Values::U16(ds.read_u16().map_err(e)?),
            h5::DType::U32 => Values::U32(ds.read_u32().map_err(e)?),
            h5::DType::U64 => Values::U64(ds.read_u64().map_err(e)?),
            h5::DType::Enum(names) if is_bool_enum(&names) => Values::Bool(
                ds.read_u8()
                    .map_err(e)?
                    .into_iter()
                    .map(|b| b != 0)
                    .collect(),
            ),
            h5::DType::String | h5::DType::VariableLengthString => {
                Values::Str(ds.read_string().map_err(e)?)
            }
            other => {
                return Err(DataError::UnsupportedType {
                    path: self.path.to_path_buf(),
                    key: key.to_string(),
                    dtype: other.to_string(),
                });
            }
        })
    }

    fn infos(&self, n: u64) -> Result<Vec<InfoColumn>> {
        let group = self.file.group("infos").map_err(|e| self.err(e))?;
        let mut names = group.datasets().map_err(|e| self.err(e))?;
        names.sort();
        names
            .par_iter()
            .map(|name| {
                let key = format!("infos/{name}");
                let shape = self.rows(&key, n)?;
                let values = self.values(&key, &self.dataset(&key)?)?;
                let values = match values {
                    Values::F32(_) | Values::F64(_) => {
                        Values::F32(self.to_f32(&key, values, &shape)?)
                    }
                    Values::Str(_) => {
                        return Err(DataError::UnsupportedType {
                            path: self.path.to_path_buf(),
                            key,
                            dtype: "str (per-step infos must be numbers)".into(),
                        });
                    }
                    v => v,
                };
                Ok(InfoColumn {
                    name: name.clone(),
                    step_shape: shape[1..].iter().map(|&d| d as u32).collect(),
                    values,
                })
            })
            .collect()
    }

    fn meta_group(&self, group: &h5::Group, prefix: &str) -> Result<BTreeMap<String, MetaNode>> {
        let mut tree = BTreeMap::new();
        for (name, ds) in group.iter_datasets().map_err(|e| self.err(e))? {
            let key = format!("{prefix}/{name}");
            let shape = ds.shape().map_err(|e| self.err(e))?;
            let values = self.values(&key, &ds)?;
            match &values {
                Values::F32(v) => check_finite(
                    self.path,
                    &key,
                    &shape,
                    v.iter().map(|x| x.is_finite()),
                    |i| non_finite_name(f64::from(v[i])),
                )?,
                Values::F64(v) => check_finite(
                    self.path,
                    &key,
                    &shape,
                    v.iter().map(|x| x.is_finite()),
                    |i| non_finite_name(v[i]),
                )?,
                _ => {}
            }
            tree.insert(name, MetaNode::Array(MetaArray { shape, values }));
        }
        for (name, sub) in group.iter_groups().map_err(|e| self.err(e))? {
            let key = format!("{prefix}/{name}");
            tree.insert(name, MetaNode::Group(self.meta_group(&sub, &key)?));
        }
        Ok(tree)
    }
}

/// The zero of an element's type (a helper so `each_values!` can compare any element).
fn zero_of<T: Default>(_: &T) -> T {
    T::default()
}

fn is_bool_enum(names: &[String]) -> bool {
    names.len() == 2 && names.iter().any(|n| n == "FALSE") && names.iter().any(|n| n == "TRUE")
}

fn non_finite_name(x: f64) -> String {
    if x.is_nan() {
        "NaN".into()
    } else if x > 0.0 {
        "inf".into()
    } else {
        "-inf".into()
    }
}

/// Fails on the first `false` in `ok`, naming the key and the multi-index of that element.
fn check_finite(
    path: &Path,
    key: &str,
    shape: &[u64],
    mut ok: impl Iterator<Item = bool>,
    what: impl FnOnce(usize) -> String,
) -> Result<()> {
    match ok.position(|fine| !fine) {
        None => Ok(()),
        Some(flat) => Err(DataError::NonFinite {
            path: path.to_path_buf(),
            key: key.to_string(),
            index: format_index(flat as u64, shape),
            what: what(flat),
        }),
    }
}

/// `[17]`, `[17, 3]`: the multi-index of a flat element index in a row-major array. A
/// `[n, 1]` array is indexed as if it were `[n]`, as D4RL users think of `rewards`.
fn format_index(flat: u64, shape: &[u64]) -> String {
    let dims: Vec<u64> = match shape {
        [n, 1] => vec![*n],
        [] => vec![1],
        s => s.to_vec(),
    };
    let mut rest = flat;
    let mut index = vec![0u64; dims.len()];
    for (i, &d) in dims.iter().enumerate().rev() {
        let d = d.max(1);
        index[i] = rest % d;
        rest /= d;
    }
    let parts: Vec<String> = index.iter().map(|i| i.to_string()).collect();
    format!("[{}]", parts.join(", "))
}

/// How `write_d4rl` stores the big arrays.
#[derive(Clone, Copy, Debug)]
pub struct WriteOptions {
    /// gzip level 1-9, or 0 for uncompressed contiguous storage.
    pub gzip: u32,
}

impl Default for WriteOptions {
    fn default() -> Self {
        WriteOptions { gzip: 1 }
    }
}

/// Writes `data` in the D4RL layout to `path` (which should be a temporary name; the caller
/// renames it when complete).
pub fn write_d4rl(path: &Path, data: &D4rlFile, opts: WriteOptions) -> Result<()> {
    let n = data.steps.len() as u64;
    let s = &data.steps;
    let mut fb = h5::FileBuilder::new();
    let bool_type = bool_enum_type(path)?;

    let chunk_rows = n.clamp(1, 10_000);
    let put_f32 = |fb: &mut h5::FileBuilder, name: &str, v: &[f32], cols: usize| {
        let shape: Vec<u64> = if cols == 0 {
            vec![n]
        } else {
            vec![n, cols as u64]
        };
        let ds = fb.create_dataset(name);
        ds.with_f32_data(v).with_shape(&shape);
        compress(ds, &shape, chunk_rows, opts);
    };
    put_f32(&mut fb, "observations", &s.observations, s.obs_dim);
    put_f32(&mut fb, "actions", &s.actions, s.act_dim);
    put_f32(&mut fb, "rewards", &data.rewards, 0);
    if let Some(next) = &s.next_observations {
        put_f32(&mut fb, "next_observations", next, s.obs_dim);
    }
    for (name, flags) in [("terminals", &s.terminals), ("timeouts", &s.timeouts)] {
        let bytes: Vec<u8> = flags.iter().map(|&b| u8::from(b)).collect();
        let ds = fb.create_dataset(name);
        ds.with_enum_u8_data(bool_type.clone(), &bytes)
            .with_shape(&[n]);
        compress(ds, &[n], chunk_rows, opts);
    }

    if !s.infos.is_empty() {
        let mut group = fb.create_group("infos");
        for info in &s.infos {
            let mut shape = vec![n];
            shape.extend(info.step_shape.iter().map(|&d| u64::from(d)));
            let ds = group.create_dataset(&info.name);
            put_values(ds, &info.values, &bool_type);
            ds.with_shape(&shape);
            compress(ds, &shape, chunk_rows, opts);
        }
        fb.add_group(group.finish());
    }
    if !data.metadata.is_empty() {
        let mut group = fb.create_group("metadata");
        write_meta(&mut group, &data.metadata, &bool_type);
        fb.add_group(group.finish());
    }
    fb.write(path).map_err(|e| write_err(path, e.to_string()))
}

pub(crate) fn write_err(path: &Path, detail: String) -> DataError {
    DataError::Hdf5Write {
        path: PathBuf::from(path),
        detail,
    }
}

/// h5py's bool: an enum over int8 with FALSE = 0 and TRUE = 1 (`path`, the file being written,
/// names it in the error).
pub(crate) fn bool_enum_type(path: &Path) -> Result<h5::Datatype> {
    h5::EnumTypeBuilder::with_base(h5::make_i8_type())
        .value("FALSE", 0)
        .value("TRUE", 1)
        .build()
        .map_err(|e| write_err(path, e.to_string()))
}

fn compress(ds: &mut h5::DatasetBuilder, shape: &[u64], chunk_rows: u64, opts: WriteOptions) {
    if opts.gzip > 0 && shape.first().is_some_and(|&n| n > 0) {
        let mut chunk = shape.to_vec();
        chunk[0] = chunk_rows.min(shape[0]);
        ds.with_chunks(&chunk).with_deflate(opts.gzip);
    }
}

fn put_values(ds: &mut h5::DatasetBuilder, values: &Values, bool_type: &h5::Datatype) {
    match values {
        Values::F32(v) => ds.with_f32_data(v),
        Values::F64(v) => ds.with_f64_data(v),
        Values::I8(v) => ds.with_i8_data(v),
        Values::I16(v) => ds.with_i16_data(v),
        Values::I32(v) => ds.with_i32_data(v),
        Values::I64(v) => ds.with_i64_data(v),
        Values::U8(v) => ds.with_u8_data(v),
        Values::U16(v) => ds.with_u16_data(v),
        Values::U32(v) => ds.with_u32_data(v),
        Values::U64(v) => ds.with_u64_data(v),
        Values::Bool(v) => {
            let bytes: Vec<u8> = v.iter().map(|&b| u8::from(b)).collect();
            ds.with_enum_u8_data(bool_type.clone(), &bytes)
        }
        Values::Str(v) => {
            let refs: Vec<&str> = v.iter().map(String::as_str).collect();
            ds.with_vlen_strings(&refs)
        }
    };
}

fn write_meta(
    group: &mut h5::GroupBuilder,
    tree: &BTreeMap<String, MetaNode>,
    bool_type: &h5::Datatype,
) {
    for (name, node) in tree {
        match node {
            MetaNode::Array(arr) => {
                let ds = group.create_dataset(name);
                put_values(ds, &arr.values, bool_type);
                ds.with_shape(&arr.shape);
            }
            MetaNode::Group(sub) => {
                let mut child = group.create_group(name);
                write_meta(&mut child, sub, bool_type);
                group.add_group(child.finish());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn indexes_name_rows_and_columns() {
        assert_eq!(format_index(17, &[100]), "[17]");
        assert_eq!(format_index(17, &[100, 1]), "[17]");
        assert_eq!(format_index(2 * 11 + 5, &[100, 11]), "[2, 5]");
        assert_eq!(format_index(7, &[4, 2, 2]), "[1, 1, 1]");
    }
}
