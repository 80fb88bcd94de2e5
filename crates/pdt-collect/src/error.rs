use std::path::PathBuf;

/// Everything collecting a dataset can fail at, each with what and where.
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    #[error(transparent)]
    Env(#[from] pdt_env::EnvError),
    #[error(transparent)]
    Data(#[from] pdt_data::DataError),
    #[error("{env}: no transitions were collected")]
    Empty { env: String },
    #[error("{}: {detail}", path.display())]
    Cache { path: PathBuf, detail: String },
    #[error("collection interrupted at ARS iteration {iteration}")]
    Interrupted { iteration: usize },
    #[error("SAC training stopped at env step {env_steps}, saved in {}; run the same command again to resume", dir.display())]
    SacInterrupted { env_steps: u64, dir: PathBuf },
    #[error("{detail}")]
    Registry { detail: String },
    #[error("{env}: {what}")]
    Unsupported { env: String, what: String },
    #[error("{}: another pdt process is building {name} here now; wait for it to end", root.display())]
    Busy { name: String, root: PathBuf },
}

pub type Result<T> = std::result::Result<T, CollectError>;

/// Why `datasets/registry.toml`, compiled in, does not read.
#[derive(Debug, thiserror::Error)]
pub enum RegistryError {
    /// The TOML parser's own message.
    #[error("{0}")]
    Toml(toml::de::Error),
    #[error(
        "{name}: a registry name is {ns}NAME (pdt's regenerations never wear D4RL's names)",
        ns = crate::registry::NAMESPACE
    )]
    Name { name: String },
    /// An entry whose recipe is no collection request.
    #[error("{name}: {err}")]
    Recipe {
        name: String,
        err: Box<CollectError>,
    },
}
