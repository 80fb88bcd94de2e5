//! Experiment files (`experiments/*.toml`) and the job graph they make.
//!
//! A file names datasets, methods, label sizes, seeds and budgets; [`Experiment::plan`] turns it
//! into [`Job`]s, each one `pdt` command line with the jobs it waits for: a registry dataset not
//! built yet is built first; one reward-free pre-training per (dataset, seed, mask variant) is
//! shared by every label size and freeze variant that fine-tunes from it; BC trains once on the
//! pool and is evaluated by a job of its own; DT, CQL and CQL+BC run per label size. Label
//! subsets and training seeds are both the experiment's seed, so every method of a seed sees the
//! same labelled trajectories.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{LabError, Result};

/// A complete experiment file, every key with its meaning (`pdt experiment --help` and README
/// show it; a test plans it, so it stays valid).
pub const EXAMPLE: &str = r#"# experiments/mine.toml: PDT against the baselines on two datasets.
name = "mine"                       # runs/mine/ (default: the file's name)
datasets = [
    "hopper-medium-v2",             # a registry name (`pdt datasets list`; built first if needed)
    "../datasets/hopper-medium-replay",  # or a dataset directory, relative to this file
]
# pdt, pdt-no-mask, pdt-no-rtg-head, pdt-freeze-attn, pdt-freeze-attn-mlp, dt, bc, cql, cql-bc
methods = ["pdt", "dt", "bc", "cql", "cql-bc"]
labels = [10, 25, "all"]            # reward-labelled trajectories; "all" is the paper's "full"
seeds = [0, 1, 2]                   # each one the training seed and the labelled subset's
# threads = 2                       # per job (default: the cores shared out among --jobs)

[budget]                            # the paper's, unless given here
pretrain_steps = 100000             # reward-free pre-training
bc_steps = 100000                   # BC on the whole pool (default: pretrain_steps)
epochs = 10                         # fine-tuning, DT, CQL, CQL+BC: evaluated after each epoch,
steps_per_epoch = 1000              #   scored by the mean of the last five evaluations
cql_steps_per_epoch = 1000          # CQL's and CQL+BC's (default: steps_per_epoch)
eval_episodes = 10                  # rollouts per evaluation (BC: five times as many, once)

[model]                             # the transformer, as `pdt pretrain --config` reads it
embed_dim = 128
n_layer = 3
context = 20

[train]                             # its optimisation, in every transformer job
lr = 1e-4
batch_size = 64

[cql]                               # CQL and CQL+BC, as `pdt train cql --config` reads it
hidden = 256
"#;

/// The methods an experiment compares (the paper's Table 1, Table 2, Figure 4 and maze2d's
/// ablation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    Pdt,
    PdtNoMask,
    PdtNoRtgHead,
    PdtFreezeAttn,
    PdtFreezeAttnMlp,
    Dt,
    Bc,
    Cql,
    CqlBc,
}

impl Method {
    pub const ALL: [Method; 9] = [
        Method::Pdt,
        Method::PdtNoMask,
        Method::PdtNoRtgHead,
        Method::PdtFreezeAttn,
        Method::PdtFreezeAttnMlp,
        Method::Dt,
        Method::Bc,
        Method::Cql,
        Method::CqlBc,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Method::Pdt => "pdt",
            Method::PdtNoMask => "pdt-no-mask",
            Method::PdtNoRtgHead => "pdt-no-rtg-head",
            Method::PdtFreezeAttn => "pdt-freeze-attn",
            Method::PdtFreezeAttnMlp => "pdt-freeze-attn-mlp",
            Method::Dt => "dt",
            Method::Bc => "bc",
            Method::Cql => "cql",
            Method::CqlBc => "cql-bc",
        }
    }

    pub fn parse(s: &str) -> Option<Method> {
        Method::ALL.into_iter().find(|m| m.name() == s)
    }

    /// Fine-tunes a pre-trained model (and so needs a pre-training job).
    pub fn fine_tunes(self) -> bool {
        matches!(
            self,
            Method::Pdt
                | Method::PdtNoMask
                | Method::PdtNoRtgHead
                | Method::PdtFreezeAttn
                | Method::PdtFreezeAttnMlp
        )
    }

    /// Uses labelled trajectories (every method but BC).
    pub fn labelled(self) -> bool {
        self != Method::Bc
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A label size: a number of reward-labelled trajectories, or all of them (the paper's "full").
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Labels {
    Count(usize),
    All,
}

impl Labels {
    pub fn arg(self) -> String {
        match self {
            Labels::Count(n) => n.to_string(),
            Labels::All => "all".into(),
        }
    }
}

impl fmt::Display for Labels {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Labels::Count(n) => write!(f, "{n}"),
            Labels::All => f.write_str("full"),
        }
    }
}

impl Serialize for Labels {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        match self {
            Labels::Count(n) => s.serialize_u64(*n as u64),
            Labels::All => s.serialize_str("all"),
        }
    }
}

impl<'de> Deserialize<'de> for Labels {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            N(u64),
            S(String),
        }
        match Raw::deserialize(d)? {
            Raw::N(0) => Err(serde::de::Error::custom("a label size must be at least 1")),
            Raw::N(n) => Ok(Labels::Count(n as usize)),
            Raw::S(s) if s == "all" || s == "full" => Ok(Labels::All),
            Raw::S(s) => Err(serde::de::Error::custom(format!(
                "label size `{s}`: a number of trajectories, or \"all\""
            ))),
        }
    }
}

/// Budgets: the paper's (pre-training 100k steps; fine-tuning evaluated after every epoch, the
/// score the mean of the last five) unless the file says otherwise.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Budget {
    pub pretrain_steps: u64,
    /// BC's steps on the pool (default: `pretrain_steps`).
    pub bc_steps: Option<u64>,
    /// Fine-tuning, DT, CQL and CQL+BC: epochs x steps per epoch, evaluated after each epoch.
    pub epochs: u64,
    pub steps_per_epoch: u64,
    /// CQL's and CQL+BC's steps per epoch, if not `steps_per_epoch`.
    pub cql_steps_per_epoch: Option<u64>,
    /// Rollouts after each epoch (BC: five times as many, once).
    pub eval_episodes: usize,
}

impl Default for Budget {
    fn default() -> Self {
        Budget {
            pretrain_steps: 100_000,
            bc_steps: None,
            epochs: 10,
            steps_per_epoch: 1_000,
            cql_steps_per_epoch: None,
            eval_episodes: 10,
        }
    }
}

/// An experiment file as written.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExperimentFile {
    /// Names `runs/NAME` (default: the file's stem).
    pub name: Option<String>,
    /// Registry names (`pdt datasets list`) or dataset directories.
    pub datasets: Vec<String>,
    pub methods: Vec<String>,
    #[serde(default = "default_labels")]
    pub labels: Vec<Labels>,
    #[serde(default = "default_seeds")]
    pub seeds: Vec<u64>,
    /// Compute threads per job (default: the cores shared out among concurrent jobs).
    pub threads: Option<usize>,
    #[serde(default)]
    pub budget: Budget,
    /// The transformer's `[model]` settings (pre-training, DT and BC), as a config file's.
    pub model: Option<toml::Table>,
    /// The transformer's `[train]` settings (all its jobs: lr, warmup_steps, batch_size, ...).
    pub train: Option<toml::Table>,
    /// CQL's `[cql]` settings (CQL and CQL+BC), as a config file's.
    pub cql: Option<toml::Table>,
}

fn default_labels() -> Vec<Labels> {
    vec![Labels::Count(10), Labels::Count(25), Labels::All]
}

fn default_seeds() -> Vec<u64> {
    vec![0, 1, 2]
}

/// A dataset of an experiment: a registry entry (built or not) or a directory.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetRef {
    /// As the file wrote it.
    pub arg: String,
    /// The name the report uses (a registry name, or the directory's name).
    pub name: String,
    /// A registry dataset that is not built yet: the plan builds it first.
    pub build: bool,
}

/// A checked experiment.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Experiment {
    pub name: String,
    pub datasets: Vec<DatasetRef>,
    pub methods: Vec<Method>,
    pub labels: Vec<Labels>,
    pub seeds: Vec<u64>,
    pub threads: Option<usize>,
    pub budget: Budget,
    pub model: Option<toml::Table>,
    pub train: Option<toml::Table>,
    pub cql: Option<toml::Table>,
}

/// What a job does (its outputs follow from it).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum JobKind {
    /// `pdt datasets build`.
    Build,
    Pretrain,
    /// `pdt finetune`, `pdt train dt|cql|cql-bc`: trained and scored by the protocol.
    Train,
    /// `pdt train bc`: trained on the pool, scored by an [`JobKind::Eval`] job.
    TrainBc,
    Eval,
}

/// One node of the graph: a `pdt` command line and what it waits for.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Job {
    /// Unique in the experiment; also its directory's name under `runs/NAME/`.
    pub id: String,
    pub kind: JobKind,
    /// The jobs that must finish first.
    pub deps: Vec<String>,
    /// `pdt`'s arguments (the program not included).
    pub args: Vec<String>,
    /// What its score is of (the jobs that produce one).
    pub cell: Option<Cell>,
}

/// Which table cell a job's score belongs to.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Cell {
    pub dataset: String,
    pub method: Method,
    /// `None` for BC (the whole pool, no labels).
    pub labels: Option<Labels>,
    pub seed: u64,
}

/// The graph, in an order where every job comes after its dependencies.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Plan {
    pub experiment: Experiment,
    pub root: PathBuf,
    /// Compute threads per job.
    pub threads: usize,
    pub jobs: Vec<Job>,
}

/// The files a job leaves in its directory.
pub mod files {
    pub const SUMMARY: &str = "summary.json";
    pub const COMMAND: &str = "command.txt";
    pub const STDERR: &str = "stderr.log";
    pub const ERROR: &str = "error.txt";
    pub const CHECKPOINT: &str = "ckpt.mpk";
    /// The plan, beside the jobs.
    pub const PLAN: &str = "plan.json";
}

impl Experiment {
    /// Reads and checks a file: unknown keys, methods, label sizes or datasets are refused
    /// with the valid ones listed, before anything runs.
    pub fn load(path: &Path) -> Result<Experiment> {
        let text = std::fs::read_to_string(path).map_err(|e| LabError::io(path, e))?;
        let file: ExperimentFile = toml::from_str(&text).map_err(|e| LabError::Experiment {
            path: path.to_path_buf(),
            detail: e.message().to_string() + &toml_where(&text, e.span()),
        })?;
        let stem = path
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("experiment");
        Experiment::check(file, stem, path.parent().unwrap_or(Path::new("."))).map_err(|detail| {
            LabError::Experiment {
                path: path.to_path_buf(),
                detail,
            }
        })
    }

    /// Checks a parsed file; relative dataset paths are taken from `base` or the working
    /// directory.
    pub fn check(
        file: ExperimentFile,
        stem: &str,
        base: &Path,
    ) -> std::result::Result<Self, String> {
        let name = file.name.clone().unwrap_or_else(|| stem.to_string());
        if name.is_empty()
            || !name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
        {
            return Err(format!(
                "name `{name}`: letters, digits, `-`, `_` and `.` only (it names runs/NAME)"
            ));
        }
        let nonempty = |what: &str, n: usize| match n {
            0 => Err(format!("`{what}` is empty")),
            _ => Ok(()),
        };
        nonempty("datasets", file.datasets.len())?;
        nonempty("methods", file.methods.len())?;
        nonempty("labels", file.labels.len())?;
        nonempty("seeds", file.seeds.len())?;
        let methods = file
            .methods
            .iter()
            .map(|m| {
                Method::parse(m).ok_or_else(|| {
                    let valid: Vec<&str> = Method::ALL.iter().map(|m| m.name()).collect();
                    format!("unknown method `{m}` (valid: {})", valid.join(", "))
                })
            })
            .collect::<std::result::Result<Vec<_>, _>>()?;
        let mut datasets: Vec<DatasetRef> = Vec::new();
        for d in &file.datasets {
            let r = dataset_ref(d, base)?;
            // Names key the jobs' directories and the table's rows.
            if let Some(other) = datasets.iter().find(|o| o.name == r.name) {
                if other.arg == r.arg {
                    continue;
                }
                return Err(format!(
                    "datasets `{}` and `{d}` are both named `{}` (rename a directory)",
                    other.arg, r.name
                ));
            }
            datasets.push(r);
        }
        let b = &file.budget;
        if b.epochs == 0 || b.steps_per_epoch == 0 || b.eval_episodes == 0 || b.pretrain_steps == 0
        {
            return Err("budget: pretrain_steps, epochs, steps_per_epoch and eval_episodes must be at least 1".into());
        }
        check_sections(&file)?;
        if file.threads == Some(0) {
            return Err("threads: at least 1 (leave it out to share the cores among jobs)".into());
        }
        Ok(Experiment {
            name,
            datasets,
            methods: dedup(methods),
            labels: dedup(file.labels),
            seeds: dedup(file.seeds),
            threads: file.threads,
            budget: file.budget,
            model: file.model,
            train: file.train,
            cql: file.cql,
        })
    }

    /// The job graph under `runs/NAME`, each job given `threads` compute threads if asked,
    /// else the file's `threads`, else the count an earlier run of this experiment used, else
    /// `fallback`. Results depend on the thread count: keeping the first run's makes the jobs a
    /// later run resumes continue exactly and the ones it starts match the finished ones.
    pub fn plan_under(&self, runs: &Path, threads: Option<usize>, fallback: usize) -> Result<Plan> {
        let root = std::path::absolute(runs.join(&self.name)).map_err(|e| LabError::io(runs, e))?;
        let threads = threads
            .or(self.threads)
            .or_else(|| Plan::read(&root).ok().map(|p| p.threads))
            .unwrap_or(fallback);
        Ok(self.plan(&root, threads))
    }

    /// The job graph under `root` (`runs/NAME`), each job given `threads` compute threads.
    pub fn plan(&self, root: &Path, threads: usize) -> Plan {
        let root = root.to_path_buf();
        let per_job = threads.max(1);
        let threads = per_job.to_string();
        let dir = |id: &str| root.join(id);
        let path = |p: PathBuf| p.display().to_string();
        let b = &self.budget;
        let mut jobs: Vec<Job> = Vec::new();
        // Pre-training, DT and BC read [model] and [train]; fine-tuning only [train] (the
        // pre-trained weights fix the model).
        let some = |t: &Option<toml::Table>| t.is_some();
        let model_cfg =
            (some(&self.model) || some(&self.train)).then(|| path(root.join("model.toml")));
        let train_cfg = some(&self.train).then(|| path(root.join("train.toml")));
        let cql_cfg = some(&self.cql).then(|| path(root.join("cql.toml")));
        for d in &self.datasets {
            let key = d.name.clone();
            let mut data_deps = Vec::new();
            if d.build {
                let id = format!("build-{key}");
                jobs.push(Job {
                    id: id.clone(),
                    kind: JobKind::Build,
                    deps: Vec::new(),
                    args: vec![
                        "datasets".into(),
                        "build".into(),
                        d.arg.clone(),
                        "--threads".into(),
                        threads.clone(),
                        "--json".into(),
                    ],
                    cell: None,
                });
                data_deps.push(id);
            }
            // Every training job's shared flags.
            let train = |id: &str, seed: u64, config: &Option<String>| {
                let mut a = vec![
                    "--data".into(),
                    d.arg.clone(),
                    "--out".into(),
                    path(dir(id).join(files::CHECKPOINT)),
                    "--run-dir".into(),
                    path(dir(id)),
                    "--seed".into(),
                    seed.to_string(),
                    "--threads".into(),
                    threads.clone(),
                    "--json".into(),
                ];
                if let Some(c) = config {
                    a.extend(["--config".into(), c.clone()]);
                }
                a
            };
            let protocol = |steps_per_epoch: u64| {
                vec![
                    "--epochs".into(),
                    b.epochs.to_string(),
                    "--steps-per-epoch".into(),
                    steps_per_epoch.to_string(),
                    "--eval-episodes".into(),
                    b.eval_episodes.to_string(),
                ]
            };
            for &seed in &self.seeds {
                let mut pretrained: BTreeMap<bool, String> = BTreeMap::new();
                for mask in [true, false] {
                    let wanted = self
                        .methods
                        .iter()
                        .any(|m| m.fine_tunes() && ((*m == Method::PdtNoMask) != mask));
                    if !wanted {
                        continue;
                    }
                    let id = match mask {
                        true => format!("pretrain-{key}-s{seed}"),
                        false => format!("pretrain-no-mask-{key}-s{seed}"),
                    };
                    let mut args = vec!["pretrain".into()];
                    args.extend(train(&id, seed, &model_cfg));
                    args.extend(["--steps".into(), b.pretrain_steps.to_string()]);
                    if !mask {
                        args.push("--no-rtg-mask".into());
                    }
                    jobs.push(Job {
                        id: id.clone(),
                        kind: JobKind::Pretrain,
                        deps: data_deps.clone(),
                        args,
                        cell: None,
                    });
                    pretrained.insert(mask, id);
                }
                for &method in &self.methods {
                    let cell = |labels| Cell {
                        dataset: key.clone(),
                        method,
                        labels,
                        seed,
                    };
                    if method == Method::Bc {
                        let id = format!("bc-{key}-s{seed}");
                        let mut args = vec!["train".into(), "bc".into()];
                        args.extend(train(&id, seed, &model_cfg));
                        args.extend([
                            "--steps".into(),
                            b.bc_steps.unwrap_or(b.pretrain_steps).to_string(),
                        ]);
                        jobs.push(Job {
                            id: id.clone(),
                            kind: JobKind::TrainBc,
                            deps: data_deps.clone(),
                            args,
                            cell: None,
                        });
                        let eval = format!("eval-{id}");
                        jobs.push(Job {
                            args: vec![
                                "eval".into(),
                                "--checkpoint".into(),
                                path(dir(&id).join(files::CHECKPOINT)),
                                "--episodes".into(),
                                (5 * b.eval_episodes).to_string(),
                                "--seed".into(),
                                seed.to_string(),
                                "--threads".into(),
                                threads.clone(),
                                "--json".into(),
                            ],
                            id: eval,
                            kind: JobKind::Eval,
                            deps: vec![id],
                            cell: Some(cell(None)),
                        });
                        continue;
                    }
                    for &labels in &self.labels {
                        let id = format!("{method}-{key}-l{}-s{seed}", labels.arg());
                        let subset = [
                            "--trajectories".into(),
                            labels.arg(),
                            "--subset-seed".into(),
                            seed.to_string(),
                        ];
                        let (mut args, deps, config, per_epoch): (Vec<String>, _, _, _) =
                            match method {
                                Method::Dt => (
                                    vec!["train".into(), "dt".into()],
                                    data_deps.clone(),
                                    &model_cfg,
                                    b.steps_per_epoch,
                                ),
                                Method::Cql | Method::CqlBc => (
                                    vec!["train".into(), method.name().into()],
                                    data_deps.clone(),
                                    &cql_cfg,
                                    b.cql_steps_per_epoch.unwrap_or(b.steps_per_epoch),
                                ),
                                _ => {
                                    let pre = &pretrained[&(method != Method::PdtNoMask)];
                                    let mut a: Vec<String> = vec![
                                        "finetune".into(),
                                        "--checkpoint".into(),
                                        path(dir(pre).join(files::CHECKPOINT)),
                                    ];
                                    match method {
                                        Method::PdtNoRtgHead => a.push("--no-rtg-head".into()),
                                        Method::PdtFreezeAttn => {
                                            a.extend(["--freeze".into(), "attention".into()])
                                        }
                                        Method::PdtFreezeAttnMlp => {
                                            a.extend(["--freeze".into(), "attention-mlp".into()])
                                        }
                                        _ => {}
                                    }
                                    (a, vec![pre.clone()], &train_cfg, b.steps_per_epoch)
                                }
                            };
                        args.extend(train(&id, seed, config));
                        args.extend(subset);
                        args.extend(protocol(per_epoch));
                        jobs.push(Job {
                            id,
                            kind: JobKind::Train,
                            deps,
                            args,
                            cell: Some(cell(Some(labels))),
                        });
                    }
                }
            }
        }
        Plan {
            experiment: self.clone(),
            root,
            threads: per_job,
            jobs,
        }
    }
}

impl Plan {
    pub fn job_dir(&self, job: &Job) -> PathBuf {
        self.root.join(&job.id)
    }

    /// The checkpoint a training job writes: present without a summary means interrupted.
    pub fn checkpoint(&self, job: &Job) -> Option<PathBuf> {
        matches!(
            job.kind,
            JobKind::Pretrain | JobKind::Train | JobKind::TrainBc
        )
        .then(|| self.job_dir(job).join(files::CHECKPOINT))
    }

    /// Writes what the jobs read besides their flags (`model.toml`, `cql.toml`) and the plan
    /// itself, which `pdt report` reads.
    pub fn write_inputs(&self) -> Result<()> {
        std::fs::create_dir_all(&self.root).map_err(|e| LabError::io(&self.root, e))?;
        let write = |name: &str, sections: &[(&str, &Option<toml::Table>)]| -> Result<()> {
            let mut doc = toml::Table::new();
            for (section, table) in sections {
                if let Some(t) = table {
                    doc.insert(section.to_string(), toml::Value::Table(t.clone()));
                }
            }
            if doc.is_empty() {
                return Ok(());
            }
            let path = self.root.join(name);
            let text = toml::to_string(&doc).map_err(|e| LabError::io(&path, e))?;
            Ok(pdt_data::write_atomic(&path, text.as_bytes())?)
        };
        let x = &self.experiment;
        write("model.toml", &[("model", &x.model), ("train", &x.train)])?;
        write("train.toml", &[("train", &x.train)])?;
        write("cql.toml", &[("cql", &x.cql)])?;
        let path = self.root.join(files::PLAN);
        let json = serde_json::to_vec_pretty(self).map_err(|e| LabError::io(&path, e))?;
        Ok(pdt_data::write_atomic(&path, &json)?)
    }

    /// Reads a plan written by [`Plan::write_inputs`].
    pub fn read(root: &Path) -> Result<Plan> {
        let path = root.join(files::PLAN);
        let bytes = std::fs::read(&path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => LabError::NotARun(root.to_path_buf()),
            _ => LabError::io(&path, e),
        })?;
        serde_json::from_slice(&bytes)
            .map_err(|e| LabError::io(&path, format!("not a pdt plan: {e}")))
    }
}

/// `[model]`, `[train]` and `[cql]` as the jobs will read them: a typo fails here, not in every
/// job an hour later.
fn check_sections(file: &ExperimentFile) -> std::result::Result<(), String> {
    let doc = |sections: &[(&str, &Option<toml::Table>)]| {
        let mut t = toml::Table::new();
        for (name, section) in sections {
            if let Some(s) = section {
                t.insert(name.to_string(), toml::Value::Table(s.clone()));
            }
        }
        toml::Value::Table(t)
    };
    let transformer: pdt_train::TrainConfig =
        doc(&[("model", &file.model), ("train", &file.train)])
            .try_into()
            .map_err(|e: toml::de::Error| format!("[model] / [train]: {}", e.message()))?;
    transformer.validate().map_err(|e| e.to_string())?;
    let _: pdt_rl::RlConfig = doc(&[("cql", &file.cql)])
        .try_into()
        .map_err(|e: toml::de::Error| format!("[cql]: {}", e.message()))?;
    Ok(())
}

fn dedup<T: PartialEq + Clone>(v: Vec<T>) -> Vec<T> {
    let mut out: Vec<T> = Vec::new();
    for x in v {
        if !out.contains(&x) {
            out.push(x);
        }
    }
    out
}

/// A registry name, else a dataset directory (relative to the file, then to the working
/// directory).
fn dataset_ref(arg: &str, base: &Path) -> std::result::Result<DatasetRef, String> {
    if let Some(entry) = pdt_collect::registry::find(arg).map_err(|e| e.to_string())? {
        let root = pdt_collect::registry::datasets_dir();
        return Ok(DatasetRef {
            arg: arg.into(),
            name: entry.name.clone(),
            build: entry.built(&root).is_none(),
        });
    }
    let given = Path::new(arg);
    let path = [base.join(given), given.to_path_buf()]
        .into_iter()
        .find(|p| p.join("manifest.json").is_file())
        .ok_or_else(|| {
            let names: Vec<String> = pdt_collect::registry::entries()
                .map(|es| es.iter().map(|e| e.name.clone()).collect())
                .unwrap_or_default();
            format!(
                "dataset `{arg}` is neither a registry name ({}) nor a pdt dataset directory (no manifest.json)",
                names.join(", ")
            )
        })?;
    let path = path.canonicalize().unwrap_or(path);
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or(arg)
        .to_string();
    Ok(DatasetRef {
        arg: path.display().to_string(),
        name,
        build: false,
    })
}

/// " (line L: the line)" for a TOML error's span, so the line names the key.
fn toml_where(text: &str, span: Option<std::ops::Range<usize>>) -> String {
    let Some(s) = span else {
        return String::new();
    };
    let start = s.start.min(text.len());
    let line_start = text[..start].rfind('\n').map_or(0, |i| i + 1);
    let line = text[line_start..].lines().next().unwrap_or("").trim();
    let number = text[..line_start].matches('\n').count() + 1;
    format!(" (line {number}: `{line}`)")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn file(text: &str) -> std::result::Result<Experiment, String> {
        let f: ExperimentFile = toml::from_str(text).map_err(|e| e.to_string())?;
        Experiment::check(f, "t", Path::new("."))
    }

    const DATA: &str = "datasets = [\"hopper-medium-v2\"]\n";

    #[test]
    fn unknown_keys_methods_and_labels_are_refused_with_the_valid_ones() {
        let e = file(&format!("{DATA}methods = [\"pdt\", \"td3\"]")).unwrap_err();
        assert!(
            e.contains("unknown method `td3`") && e.contains("cql-bc"),
            "{e}"
        );
        let e = file(&format!("{DATA}methods = [\"pdt\"]\nepochs = 3")).unwrap_err();
        assert!(e.contains("unknown field `epochs`"), "{e}");
        let e = file(&format!("{DATA}methods = [\"pdt\"]\nlabels = [\"many\"]")).unwrap_err();
        assert!(e.contains("label size `many`"), "{e}");
        let e = file(&format!(
            "{DATA}methods = [\"pdt\"]\n[model]\nembed_dimm = 8"
        ))
        .unwrap_err();
        assert!(e.contains("[model]") && e.contains("embed_dimm"), "{e}");
        let e = file(&format!("{DATA}methods = [\"cql\"]\n[cql]\nalpha = 8")).unwrap_err();
        assert!(e.contains("[cql]") && e.contains("alpha"), "{e}");
        let e = file(&format!("{DATA}methods = [\"pdt\"]\n[model]\nn_layer = 0")).unwrap_err();
        assert!(e.contains("model.n_layer"), "{e}");
        let e = file("datasets = [\"hopper-medium-v9\"]\nmethods = [\"pdt\"]").unwrap_err();
        assert!(
            e.contains("hopper-medium-v2") && e.contains("maze2d-large-v1"),
            "{e}"
        );
    }

    #[test]
    fn the_documented_example_is_a_valid_experiment() {
        let f: ExperimentFile = toml::from_str(EXAMPLE).expect("the example parses");
        let experiments = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../experiments");
        let x = Experiment::check(f, "mine", &experiments).expect("the example checks");
        assert_eq!(
            (x.datasets.len(), x.methods.len(), x.labels.len()),
            (2, 5, 3)
        );
        // 2 datasets x 3 seeds x (pre-training + bc + its eval + 4 methods x 3 label sizes)
        let plan = x.plan(Path::new("/r"), 1);
        let built = x.datasets.iter().filter(|d| d.build).count();
        assert_eq!(plan.jobs.len() - built, 2 * 3 * (1 + 2 + 4 * 3));
    }

    #[test]
    fn a_dataset_given_twice_is_one() {
        let x = file("datasets = [\"hopper-medium-v2\", \"hopper-medium-v2\"]\nmethods = [\"dt\"]")
            .expect("a valid file");
        assert_eq!(x.datasets.len(), 1);
    }

    #[test]
    fn one_pretraining_serves_every_label_size_and_freeze_variant() {
        let x = file(&format!(
            "{DATA}methods = [\"pdt\", \"pdt-freeze-attn\", \"pdt-no-mask\", \"dt\", \"bc\", \"cql\"]\nlabels = [10, \"all\"]\nseeds = [0, 1]"
        ))
        .expect("a valid file");
        let plan = x.plan(Path::new("/r"), 1);
        let ids: Vec<&str> = plan.jobs.iter().map(|j| j.id.as_str()).collect();
        let pretrains = plan
            .jobs
            .iter()
            .filter(|j| j.kind == JobKind::Pretrain)
            .count();
        // Per seed: masked and unmasked pre-training.
        assert_eq!(pretrains, 4, "{ids:?}");
        let ft = plan
            .jobs
            .iter()
            .find(|j| j.id == "pdt-freeze-attn-hopper-medium-v2-lall-s1")
            .expect("the job");
        assert_eq!(ft.deps, ["pretrain-hopper-medium-v2-s1"]);
        assert!(ft.args.windows(2).any(|w| w == ["--trajectories", "all"]));
        let nm = plan
            .jobs
            .iter()
            .find(|j| j.id == "pdt-no-mask-hopper-medium-v2-l10-s0")
            .expect("the job");
        assert_eq!(nm.deps, ["pretrain-no-mask-hopper-medium-v2-s0"]);
        // BC: once per seed, scored by its eval job.
        let bc_eval = plan
            .jobs
            .iter()
            .find(|j| j.id == "eval-bc-hopper-medium-v2-s0")
            .expect("bc");
        assert_eq!(bc_eval.cell.as_ref().map(|c| c.labels), Some(None));
        // Ordered: every dependency comes first.
        for (i, j) in plan.jobs.iter().enumerate() {
            for d in &j.deps {
                assert!(ids[..i].contains(&d.as_str()), "{} before {d}", j.id);
            }
        }
        // 2 seeds x (2 pretrain + 3 fine-tune methods x 2 + dt x 2 + bc 2 + cql x 2)
        assert_eq!(
            plan.jobs.len() - usize::from(x.datasets[0].build),
            2 * (2 + 6 + 2 + 2 + 2)
        );
    }
}
