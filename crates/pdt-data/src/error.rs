//! The one error type of pdt-data. Every variant renders as one line that says what went wrong
//! and where (file, key, index), because that line is all a user sees at the CLI edge.

use std::path::PathBuf;

/// Result alias for this crate.
pub type Result<T, E = DataError> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The io error is part of the message, not a `source`, so the CLI prints it once.
    #[error("{}: {err}", path.display())]
    Io { path: PathBuf, err: std::io::Error },

    #[error("{}: not an HDF5 file", path.display())]
    NotHdf5 { path: PathBuf },

    #[error("{}: cannot read HDF5 ({detail}); the file may be truncated or corrupt", path.display())]
    Hdf5 { path: PathBuf, detail: String },

    #[error("{}: missing required key '{key}'", path.display())]
    MissingKey { path: PathBuf, key: String },

    #[error("{}: '{key}' has shape {shape:?}, expected {expected}", path.display())]
    Shape {
        path: PathBuf,
        key: String,
        shape: Vec<u64>,
        expected: String,
    },

    #[error("{}: '{key}' has {len} rows but 'observations' has {expected}", path.display())]
    LengthMismatch {
        path: PathBuf,
        key: String,
        len: u64,
        expected: u64,
    },

    #[error("{}: {key}{index} is {what}", path.display())]
    NonFinite {
        path: PathBuf,
        key: String,
        /// `[17]` or `[17, 3]`.
        index: String,
        /// `NaN`, `inf`, `-inf`, or `outside the float32 range`.
        what: String,
    },

    #[error("{}: '{key}' has unsupported type {dtype}", path.display())]
    UnsupportedType {
        path: PathBuf,
        key: String,
        dtype: String,
    },

    #[error("{}: not a Minari dataset pdt reads ({detail})", path.display())]
    Minari { path: PathBuf, detail: String },
    #[error("{}: cannot write it as a Minari dataset ({detail})", path.display())]
    MinariWrite { path: PathBuf, detail: String },
    #[error("{}: the file holds no transitions", path.display())]
    Empty { path: PathBuf },

    #[error("{} already exists (pass --force, or force=True in Python, to replace it)", path.display())]
    OutputExists { path: PathBuf },

    #[error("{}: not a pdt dataset ({detail})", path.display())]
    NotADataset { path: PathBuf, detail: String },

    #[error("{}: corrupt shard ({detail})", path.display())]
    CorruptShard { path: PathBuf, detail: String },

    /// A shard whose bytes do not decode, where [`DataError::CorruptShard`] is one that decodes
    /// but disagrees with the manifest.
    #[error("{}: corrupt shard ({err})", path.display())]
    Shard { path: PathBuf, err: ShardError },

    #[error("asked for {requested} labelled trajectories but the dataset has {available}")]
    SubsetTooLarge { requested: usize, available: usize },

    #[error("invalid subset '{0}': expected a positive number of trajectories or 'all'")]
    BadSubset(String),

    #[error("kitchen reward labels (--kitchen-reward) are for kitchen data, not {env}")]
    NotKitchen { env: crate::EnvId },

    #[error("{}: cannot write HDF5 ({detail})", path.display())]
    Hdf5Write { path: PathBuf, detail: String },

    #[error(
        "cannot tell the env from the file name '{name}' or its metadata/env; pass --env, or env= in Python (one of: {})",
        crate::EnvId::ALL.map(|e| e.name()).join(", ")
    )]
    EnvNotGuessed { name: String },

    #[error("{}: interrupted; nothing was written", path.display())]
    Interrupted { path: PathBuf },
}

impl DataError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        DataError::Io {
            path: path.into(),
            err: source,
        }
    }
}

/// Why a shard's bytes are not a pdt shard ([`DataError::CorruptShard`] names the file).
#[derive(Debug, thiserror::Error)]
pub enum ShardError {
    #[error("not a whole MCAP file (cut short?)")]
    NotWholeMcap,
    #[error("no MCAP footer where it belongs (cut short?)")]
    NoFooter,
    #[error("the footer points outside the file")]
    FooterOutside,
    #[error("the summary section does not match its CRC (the file is corrupt)")]
    SummaryCrc,
    #[error("no MCAP data-end record before the summary (the file is corrupt)")]
    NoDataEnd,
    #[error("the data section does not match its CRC (the file is corrupt)")]
    DataCrc,
    /// The MCAP reader's own message.
    #[error("{0}")]
    Mcap(mcap::McapError),
    #[error("the MCAP file has no summary section (was it cut short?)")]
    NoSummary,
    #[error("the chunk at byte {at}: {fault}")]
    Chunk { at: u64, fault: ChunkFault },
    #[error("a message is not a pdt.trajectory.v1 trajectory (bad magic)")]
    BadMagic,
    #[error("message ends early (needs {needs} bytes at {at})")]
    EndsEarly { needs: usize, at: usize },
    #[error("column size overflows")]
    ColumnOverflow,
    #[error("an info name is not UTF-8")]
    InfoName,
    #[error("unknown dtype code {0}")]
    UnknownDtype(u8),
    #[error("bad header length {0}")]
    HeaderLength(usize),
    #[error("{0} bytes after the last column")]
    Trailing(usize),
    #[error("trajectories disagree on their layout")]
    Layout,
    #[error("trajectories disagree on infos/{0}")]
    Infos(String),
}

/// What is wrong with one chunk of a shard.
#[derive(Debug, thiserror::Error)]
pub enum ChunkFault {
    #[error("the index points outside the file or at another record")]
    OutsideFile,
    #[error("not a chunk")]
    NotAChunk,
    /// The MCAP parser's own message.
    #[error("{0}")]
    Parse(mcap::McapError),
    #[error("it claims {size} bytes uncompressed, its index {index} (at most {max})")]
    Size { size: u64, index: u64, max: u64 },
    #[error("zstd: {0}")]
    Zstd(std::io::Error),
    #[error("unsupported compression `{0}`")]
    Compression(String),
    #[error("{got} bytes uncompressed, not {size}")]
    Decompressed { got: usize, size: u64 },
    #[error("its CRC does not match its content")]
    Crc,
    #[error("a record cut short")]
    RecordCut,
    #[error("a record of {0} bytes runs past the chunk's end")]
    RecordOverrun(u64),
    #[error("a message that does not parse")]
    Message,
    #[error("a message on channel {0}, which the file does not declare")]
    UnknownChannel(u16),
}
