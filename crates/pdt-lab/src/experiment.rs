//! Experiment files (`experiments/*.toml`) and the job graph they make.
//!
//! A file names datasets, methods, label sizes, seeds and budgets; [`Experiment::plan`] turns it
//! into [`Node`]s, each one typed [`Job`] with the jobs it waits for: a registry dataset not
//! built yet is built first; one reward-free pre-training per (dataset, seed, mask variant) is
//! shared by every label size and freeze variant that fine-tunes from it; BC trains once per
//! seed on the pool; PDT's variants, DT, CQL and CQL+BC run per label size. Every method is
//! scored by one protocol (the mean of the last five of E epoch evaluations, paper 4.1.2), from
//! the same evaluation starts for the same seed ([`pdt_job::protocol::epoch_seed`]). Each
//! experiment seed seeds four independent streams ([`stream_seed`]): the labelled subset, the
//! pre-training, every method's training, the evaluations. Every method of a seed sees the
//! same labelled trajectories and the same evaluation starts, the pairs of the paired tests.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use pdt_data::Subset;
use pdt_job::{BuildJob, Job, TrainKind, TrainRequest};
use pdt_model::{DtTarget, TokenOrder};
use pdt_train::ModelSection;
use serde::{Deserialize, Serialize};

use crate::error::{Invalid, LabError, Result};

/// A complete experiment file, every key with its meaning (`pdt experiment --help` and README
/// show it; a test plans it, so it stays valid).
pub const EXAMPLE: &str = r#"# experiments/mine.toml: PDT against the baselines on two datasets.
name = "mine"                       # runs/mine/ (default: the file's name)
datasets = [
    "pdt/hopper-medium-v0",         # a registry name (`pdt datasets list`; built first if needed)
    "../datasets/hopper-medium-replay",  # or a dataset directory, relative to this file
]
# pdt (PDT with a stop-gradient RTG head, pdt's default), pdt-joint (Eq. 2: one joint
# gradient, RTG weight 0.001), pdt-no-mask, pdt-no-rtg-head, pdt-freeze-attn, pdt-freeze-attn-mlp, dt, bc,
# cql, cql-bc
methods = ["pdt", "pdt-joint", "dt", "bc", "cql", "cql-bc"]
labels = [10, 25, "all"]            # reward-labelled trajectories; "all" is the paper's "full"
seeds = [0, 1, 2]                   # each one seeds the labelled subset, the pre-training,
                                    #   the training and the evaluations, each its own stream
# threads = 2                       # per job (default: the cores shared out among --jobs)
dt_target = "labelled-best"         # DT's and pdt-no-rtg-head's target return: the labelled
                                    #   trajectories' best (default), "chen" (Chen et al.'s) or a number

[budget]                            # the paper's, unless given here
pretrain_steps = 100000             # reward-free pre-training
bc_steps = 100000                   # BC on the whole pool (default: pretrain_steps), in `epochs` epochs
epochs = 10                         # every method: evaluated after each epoch,
steps_per_epoch = 1000              #   scored by the mean of the last five evaluations
cql_steps_per_epoch = 1000          # CQL's and CQL+BC's (default: steps_per_epoch)
eval_episodes = 10                  # rollouts per evaluation

[budget.for_labels.all]             # one label size's steps per epoch, over the ones above
steps_per_epoch = 1000              #   (a budget that grows with the labelled data)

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
#[serde(rename_all = "kebab-case", try_from = "String")]
pub enum Method {
    /// pdt's default PDT: pre-trained, fine-tuned with the RTG head behind a stop-gradient.
    Pdt,
    /// The paper's Eq. 2: one joint gradient of both losses, the RTG loss weighted by
    /// [`PDT_JOINT_RTG_WEIGHT`].
    PdtJoint,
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
    pub const ALL: [Method; 10] = [
        Method::Pdt,
        Method::PdtJoint,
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
            Method::PdtJoint => "pdt-joint",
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

    /// What tables and figures call it: a deviation from the paper carries its own name.
    pub fn label(self) -> &'static str {
        match self {
            Method::Pdt => "PDT (stop-gradient RTG head)",
            Method::PdtJoint => "PDT, Eq. 2 (joint gradient, w 0.001)",
            Method::PdtNoMask => "PDT w/o RTG mask",
            Method::PdtNoRtgHead => "PDT w/o RTG head",
            Method::PdtFreezeAttn => "PDT, attention frozen",
            Method::PdtFreezeAttnMlp => "PDT, attention + MLP frozen",
            Method::Dt => "DT",
            Method::Bc => "BC",
            Method::Cql => "CQL",
            Method::CqlBc => "CQL+BC",
        }
    }

    /// Fine-tunes a pre-trained model (and so needs a pre-training job).
    pub fn fine_tunes(self) -> bool {
        matches!(
            self,
            Method::Pdt
                | Method::PdtJoint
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

/// A name that is no method, with the valid ones.
#[derive(Debug, thiserror::Error)]
#[error("unknown method `{0}` (valid: {valid})", valid = Method::ALL.map(Method::name).join(", "))]
pub struct UnknownMethod(String);

impl TryFrom<String> for Method {
    type Error = UnknownMethod;

    fn try_from(s: String) -> std::result::Result<Method, UnknownMethod> {
        Method::parse(&s).ok_or(UnknownMethod(s))
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// `pdt-joint`'s `rtg_weight`: the joint gradient's best weight in docs/SCIENCE.md's study
/// (1, 0.1, 0.01 and 0.001 tuned; 0.001 best). Eq. 2 adds two log-likelihoods, and the action
/// term's, an MSE, is one only up to a variance the paper does not give, so Eq. 2 does not fix
/// the balance; at weight 1 the RTG loss takes over the trunk (the study's `joint-w1`). The
/// label says the weight.
pub const PDT_JOINT_RTG_WEIGHT: f64 = 0.001;

/// What tables and figures call a label size: its number, or the paper's "full" for all.
pub fn labels_name(labels: Subset) -> String {
    match labels {
        Subset::Count(n) => n.to_string(),
        Subset::All => "full".into(),
    }
}

/// Budgets: the paper's (pre-training 100k steps; fine-tuning evaluated after every epoch, the
/// score the mean of the last five) unless the file says otherwise.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Budget {
    pub pretrain_steps: u64,
    /// BC's steps on the pool (default: `pretrain_steps`), in `epochs` epochs.
    pub bc_steps: Option<u64>,
    /// Every method's epochs (fine-tuning, DT, CQL and CQL+BC: epochs x steps per epoch),
    /// evaluated after each one.
    pub epochs: u64,
    pub steps_per_epoch: u64,
    /// CQL's and CQL+BC's steps per epoch, if not `steps_per_epoch`.
    pub cql_steps_per_epoch: Option<u64>,
    /// Rollouts after each epoch.
    pub eval_episodes: usize,
    /// Steps per epoch of one label size, over the ones above (`[budget.for_labels.all]`): a
    /// budget that grows with the labelled data, where a budget study shows it must.
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub for_labels: BTreeMap<Subset, LabelBudget>,
}

/// One label size's steps per epoch (`[budget.for_labels.N]`); the epochs stay the protocol's.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LabelBudget {
    pub steps_per_epoch: Option<u64>,
    pub cql_steps_per_epoch: Option<u64>,
}

impl Budget {
    /// BC's steps per epoch: its whole budget shared out over the protocol's epochs.
    pub fn bc_steps_per_epoch(&self) -> u64 {
        (self.bc_steps.unwrap_or(self.pretrain_steps) / self.epochs.max(1)).max(1)
    }

    /// Fine-tuning's and DT's steps per epoch at `labels`.
    pub fn steps_per_epoch(&self, labels: Subset) -> u64 {
        let at = self.for_labels.get(&labels);
        at.and_then(|b| b.steps_per_epoch)
            .unwrap_or(self.steps_per_epoch)
    }

    /// CQL's and CQL+BC's at `labels`: the label size's, else `cql_steps_per_epoch`, else
    /// the transformers' at that size.
    pub fn cql_steps_per_epoch(&self, labels: Subset) -> u64 {
        let at = self.for_labels.get(&labels);
        at.and_then(|b| b.cql_steps_per_epoch)
            .or(self.cql_steps_per_epoch)
            .unwrap_or_else(|| self.steps_per_epoch(labels))
    }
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
            for_labels: BTreeMap::new(),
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
    pub methods: Vec<Method>,
    #[serde(default = "default_labels")]
    pub labels: Vec<Subset>,
    #[serde(default = "default_seeds")]
    pub seeds: Vec<u64>,
    /// Compute threads per job (default: the cores shared out among concurrent jobs).
    pub threads: Option<usize>,
    /// DT's and `pdt-no-rtg-head`'s target return (default: the labelled subset's best).
    #[serde(default)]
    pub dt_target: DtTarget,
    #[serde(default)]
    pub budget: Budget,
    /// The transformer's `[model]` settings (pre-training, DT and BC), as a config file's.
    pub model: Option<toml::Table>,
    /// The transformer's `[train]` settings (all its jobs: lr, warmup_steps, batch_size, ...).
    pub train: Option<toml::Table>,
    /// CQL's `[cql]` settings (CQL and CQL+BC), as a config file's.
    pub cql: Option<toml::Table>,
}

fn default_labels() -> Vec<Subset> {
    vec![Subset::Count(10), Subset::Count(25), Subset::All]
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
    /// The D4RL dataset whose numbers in the paper stand beside this one's: what a registry
    /// dataset regenerates, or a directory's own name.
    #[serde(default)]
    pub paper: Option<String>,
}

impl DatasetRef {
    /// The name in job ids (`pdt/hopper-medium-v0` -> `pdt-hopper-medium-v0`).
    pub fn key(&self) -> String {
        self.name.replace('/', "-")
    }

    /// Whether it is one of pdt's regenerations (a registry dataset).
    pub fn regenerated(&self) -> bool {
        self.name.starts_with(pdt_collect::registry::NAMESPACE)
    }
}

/// A checked experiment.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Experiment {
    pub name: String,
    pub datasets: Vec<DatasetRef>,
    pub methods: Vec<Method>,
    pub labels: Vec<Subset>,
    pub seeds: Vec<u64>,
    pub threads: Option<usize>,
    #[serde(default)]
    pub dt_target: DtTarget,
    pub budget: Budget,
    pub model: Option<toml::Table>,
    pub train: Option<toml::Table>,
    pub cql: Option<toml::Table>,
}

/// One node of the graph: a job, and the jobs it waits for. The job's paths are relative to
/// the plan's root (`runs/NAME/`), where it runs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Node {
    /// Unique in the experiment; also its directory's name under `runs/NAME/`.
    pub id: String,
    /// The jobs that must finish first.
    pub deps: Vec<String>,
    pub job: Job,
    /// What its score is of (the jobs that produce one).
    pub cell: Option<Cell>,
}

/// Which table cell a job's score belongs to.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Cell {
    pub dataset: String,
    pub method: Method,
    /// `None` for BC (the whole pool, no labels).
    pub labels: Option<Subset>,
    pub seed: u64,
}

/// The graph, in an order where every job comes after its dependencies.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Plan {
    pub experiment: Experiment,
    pub root: PathBuf,
    /// Compute threads per job.
    pub threads: usize,
    pub jobs: Vec<Node>,
}

/// The files a job leaves in its directory.
pub mod files {
    /// Its [`JobResult`](pdt_job::JobResult), renamed into place when the job succeeded.
    pub const SUMMARY: &str = "summary.json";
    /// The job itself, as `pdt job` reads it.
    pub const JOB: &str = "job.json";
    /// The command line that runs it again.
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
        Experiment::check(file, stem, path.parent().unwrap_or(Path::new("."))).map_err(|why| {
            LabError::Invalid {
                path: path.to_path_buf(),
                why: Box::new(why),
            }
        })
    }

    /// Checks a parsed file; relative dataset paths are taken from `base` or the working
    /// directory.
    pub fn check(
        file: ExperimentFile,
        stem: &str,
        base: &Path,
    ) -> std::result::Result<Self, Invalid> {
        let name = file.name.clone().unwrap_or_else(|| stem.to_string());
        if name.is_empty()
            || !name
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
        {
            return Err(Invalid::Name(name));
        }
        let nonempty = |what: &'static str, n: usize| match n {
            0 => Err(Invalid::Empty(what)),
            _ => Ok(()),
        };
        nonempty("datasets", file.datasets.len())?;
        nonempty("methods", file.methods.len())?;
        nonempty("labels", file.labels.len())?;
        nonempty("seeds", file.seeds.len())?;
        if let Some(&seed) = file.seeds.iter().find(|&&s| s > MAX_SEED) {
            return Err(Invalid::Seed(seed));
        }
        let mut datasets: Vec<DatasetRef> = Vec::new();
        for d in &file.datasets {
            let r = dataset_ref(d, base)?;
            // Names key the jobs' directories and the table's rows.
            if let Some(other) = datasets
                .iter()
                .find(|o| o.name == r.name || o.key() == r.key())
            {
                if other.arg == r.arg {
                    continue;
                }
                return Err(Invalid::SameName(
                    other.arg.clone(),
                    d.clone(),
                    r.name.clone(),
                ));
            }
            datasets.push(r);
        }
        let b = &file.budget;
        let zero = b
            .for_labels
            .values()
            .any(|l| [l.steps_per_epoch, l.cql_steps_per_epoch].contains(&Some(0)));
        if b.epochs == 0
            || b.steps_per_epoch == 0
            || b.cql_steps_per_epoch == Some(0)
            || b.eval_episodes == 0
            || b.pretrain_steps == 0
            || zero
        {
            return Err(Invalid::Budget);
        }
        if let Some(l) = b.for_labels.keys().find(|l| !file.labels.contains(l)) {
            return Err(Invalid::BudgetLabels(*l));
        }
        check_sections(&file)?;
        if file.threads == Some(0) {
            return Err(Invalid::Threads);
        }
        Ok(Experiment {
            name,
            datasets,
            methods: dedup(file.methods),
            labels: dedup(file.labels),
            seeds: dedup(file.seeds),
            threads: file.threads,
            dt_target: file.dt_target,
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
        self.plan(&root, threads)
    }

    /// The job graph under `root` (`runs/NAME`), each job given `threads` compute threads.
    pub fn plan(&self, root: &Path, threads: usize) -> Result<Plan> {
        let threads = threads.max(1);
        let mut jobs: Vec<Node> = Vec::new();
        for d in &self.datasets {
            let key = d.key();
            let mut data_deps = Vec::new();
            if d.build {
                let id = format!("build-{key}");
                let job = Job::Build(BuildJob {
                    dataset: d.arg.clone(),
                    threads,
                });
                jobs.push(Node {
                    id: id.clone(),
                    deps: Vec::new(),
                    job,
                    cell: None,
                });
                data_deps.push(id);
            }
            for &seed in &self.seeds {
                let runs = Runs {
                    x: self,
                    data: d,
                    seed,
                    threads,
                };
                let node =
                    |id: String,
                     deps: Vec<String>,
                     job: Job,
                     labels: Option<(Method, Option<Subset>)>| Node {
                        id,
                        deps,
                        job,
                        cell: labels.map(|(method, labels)| Cell {
                            dataset: d.name.clone(),
                            method,
                            labels,
                            seed,
                        }),
                    };
                // One pre-training per mask variant, shared by every method that fine-tunes.
                let mut pretrained: BTreeMap<bool, (String, ModelSection)> = BTreeMap::new();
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
                    let job = runs.pretrain(&id, mask)?;
                    pretrained.insert(mask, (id.clone(), pretrained_model(&job)));
                    jobs.push(node(id, data_deps.clone(), job, None));
                }
                for &method in &self.methods {
                    if method == Method::Bc {
                        let id = format!("bc-{key}-s{seed}");
                        let job = runs.bc(&id)?;
                        jobs.push(node(id, data_deps.clone(), job, Some((method, None))));
                        continue;
                    }
                    for &labels in &self.labels {
                        let id = format!("{method}-{key}-l{labels}-s{seed}");
                        let (job, deps) = match method {
                            Method::Dt => (runs.dt(&id, labels)?, data_deps.clone()),
                            Method::Cql | Method::CqlBc => {
                                (runs.cql(&id, method, labels)?, data_deps.clone())
                            }
                            _ => {
                                let (pre, model) = &pretrained[&(method != Method::PdtNoMask)];
                                (
                                    runs.finetune(&id, method, labels, pre, model)?,
                                    vec![pre.clone()],
                                )
                            }
                        };
                        jobs.push(node(id, deps, job, Some((method, Some(labels)))));
                    }
                }
            }
        }
        Ok(Plan {
            experiment: self.clone(),
            root: root.to_path_buf(),
            threads,
            jobs,
        })
    }

    /// `[model]`, `[train]` and a `[finetune]` of the target return: what every transformer
    /// job from scratch reads (fine-tuning leaves `[model]` out: the weights fix it).
    fn sections(&self, model: bool, finetune: toml::Table) -> toml::Table {
        let mut doc = toml::Table::new();
        let mut add = |name: &str, section: Option<&toml::Table>| {
            if let Some(s) = section.filter(|s| !s.is_empty()) {
                doc.insert(name.into(), toml::Value::Table(s.clone()));
            }
        };
        add("model", self.model.as_ref().filter(|_| model));
        add("train", self.train.as_ref());
        add("finetune", Some(&finetune));
        doc
    }

    /// The `[finetune]` settings of every transformer job: a target return other than the
    /// default.
    fn finetune_section(&self) -> toml::Table {
        let mut t = toml::Table::new();
        if self.dt_target != DtTarget::default() {
            t.insert("dt_target".into(), dt_target_value(self.dt_target));
        }
        t
    }
}

/// The model a pre-training job will save, which the fine-tunings it serves keep.
fn pretrained_model(job: &Job) -> ModelSection {
    let mut model = match job {
        Job::Pretrain(t) => t.config.model.clone(),
        _ => ModelSection::default(),
    };
    model.token_order.get_or_insert(TokenOrder::StateFirst);
    model
}

/// The largest experiment seed: its streams' seeds, and the evaluations' episode seeds derived
/// from them, stay distinct ([`pdt_job::protocol::epoch_seed`] keeps 32 bits for a seed).
pub const MAX_SEED: u64 = (u32::MAX as u64) / 4;

/// What an experiment seed seeds, each a stream of its own: reusing one seed would make, for
/// instance, fine-tuning draw the very batch indices pre-training drew.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stream {
    /// Which trajectories carry rewards: the same for every method of the seed.
    Subset = 0,
    /// Pre-training's initialisation and batches.
    Pretrain = 1,
    /// Each method's initialisation and batches (fine-tuning, DT, BC, CQL, CQL+BC).
    Train = 2,
    /// The evaluations' episode starts and RTG draws: the same for every method of the seed.
    Eval = 3,
}

/// `seed`'s seed for `stream`: distinct for every (seed, stream) up to [`MAX_SEED`].
pub fn stream_seed(seed: u64, stream: Stream) -> u64 {
    seed * 4 + stream as u64
}

/// The per-method builders of one (dataset, seed): each job through pdt-job's one rule
/// ([`TrainRequest::job`]), as a user's flags would make it.
struct Runs<'a> {
    x: &'a Experiment,
    data: &'a DatasetRef,
    seed: u64,
    threads: usize,
}

impl Runs<'_> {
    /// What every training job shares: its data, its files under its directory, its seed (the
    /// `stream`'s) and threads, the sections it reads.
    fn request(&self, id: &str, sections: toml::Table, stream: Stream) -> TrainRequest {
        let mut settings = serde_json::Map::new();
        let seed = stream_seed(self.seed, stream);
        settings.insert("seed".into(), seed.into());
        settings.insert("threads".into(), self.threads.into());
        TrainRequest {
            data: self.data.arg.clone().into(),
            out: Path::new(id).join(files::CHECKPOINT),
            run_dir: Some(id.into()),
            // Continued where a stop left it, when the experiment runs again.
            resume: true,
            sections: Some(sections).filter(|s| !s.is_empty()),
            settings,
            ..TrainRequest::default()
        }
    }

    /// Scored by the protocol, the same for every method: evaluated after each of the epochs.
    fn scored(&self, mut r: TrainRequest, steps_per_epoch: u64) -> TrainRequest {
        let b = &self.x.budget;
        r.epochs = Some(b.epochs);
        r.steps_per_epoch = Some(steps_per_epoch);
        r.eval_episodes = b.eval_episodes;
        r.eval_seed = Some(stream_seed(self.seed, Stream::Eval));
        r
    }

    /// On `labels` labelled trajectories, the subset the seed picks.
    fn labelled(&self, mut r: TrainRequest, labels: Subset) -> TrainRequest {
        r.settings
            .insert("trajectories".into(), labels.to_string().into());
        let seed = stream_seed(self.seed, Stream::Subset);
        r.settings.insert("subset_seed".into(), seed.into());
        r
    }

    fn transformer(&self, id: &str, stream: Stream) -> TrainRequest {
        let x = self.x;
        self.request(id, x.sections(true, x.finetune_section()), stream)
    }

    fn pretrain(&self, id: &str, mask: bool) -> Result<Job> {
        let mut r = self.transformer(id, Stream::Pretrain);
        r.settings
            .insert("steps".into(), self.x.budget.pretrain_steps.into());
        if !mask {
            r.settings.insert("rtg_mask".into(), false.into());
        }
        Ok(r.job(TrainKind::Pretrain)?)
    }

    fn bc(&self, id: &str) -> Result<Job> {
        let r = self.transformer(id, Stream::Train);
        let r = self.scored(r, self.x.budget.bc_steps_per_epoch());
        Ok(r.job(TrainKind::Bc)?)
    }

    fn dt(&self, id: &str, labels: Subset) -> Result<Job> {
        let r = self.transformer(id, Stream::Train);
        let r = self.scored(
            self.labelled(r, labels),
            self.x.budget.steps_per_epoch(labels),
        );
        Ok(r.job(TrainKind::Dt)?)
    }

    fn cql(&self, id: &str, method: Method, labels: Subset) -> Result<Job> {
        let b = &self.x.budget;
        let mut sections = toml::Table::new();
        if let Some(cql) = self.x.cql.as_ref().filter(|c| !c.is_empty()) {
            sections.insert("cql".into(), toml::Value::Table(cql.clone()));
        }
        let r = self.labelled(self.request(id, sections, Stream::Train), labels);
        let r = self.scored(r, b.cql_steps_per_epoch(labels));
        let kind = match method {
            Method::CqlBc => TrainKind::CqlBc,
            _ => TrainKind::Cql,
        };
        Ok(r.job(kind)?)
    }

    /// PDT and its variants, from the pre-training `pre` whose model is `model`.
    fn finetune(
        &self,
        id: &str,
        method: Method,
        labels: Subset,
        pre: &str,
        model: &ModelSection,
    ) -> Result<Job> {
        let x = self.x;
        let mut finetune = x.finetune_section();
        if method == Method::PdtJoint {
            finetune.insert("rtg_gradient".into(), "joint".into());
            finetune.insert("rtg_weight".into(), PDT_JOINT_RTG_WEIGHT.into());
        }
        let mut r = self.request(id, x.sections(false, finetune), Stream::Train);
        r.checkpoint = Some(Path::new(pre).join(files::CHECKPOINT));
        match method {
            Method::PdtNoRtgHead => {
                r.settings.insert("rtg_head".into(), false.into());
            }
            Method::PdtFreezeAttn => {
                r.settings.insert("freeze".into(), "attention".into());
            }
            Method::PdtFreezeAttnMlp => {
                r.settings.insert("freeze".into(), "attention-mlp".into());
            }
            _ => {}
        }
        let r = self.scored(self.labelled(r, labels), x.budget.steps_per_epoch(labels));
        Ok(r.job_from(TrainKind::Finetune, Some(model))?)
    }
}

/// A target as TOML writes it: a number, or its name.
fn dt_target_value(t: DtTarget) -> toml::Value {
    match t {
        DtTarget::Return(r) => r.into(),
        other => other.to_string().into(),
    }
}

impl Plan {
    pub fn job_dir(&self, node: &Node) -> PathBuf {
        self.root.join(&node.id)
    }

    /// The checkpoint a training job writes: present without a summary means interrupted.
    pub fn checkpoint(&self, node: &Node) -> Option<PathBuf> {
        node.job.checkpoint_out().map(|c| self.root.join(c))
    }

    /// Writes the plan, which `pdt report` and the executors read.
    pub fn write_inputs(&self) -> Result<()> {
        std::fs::create_dir_all(&self.root).map_err(|e| LabError::io(&self.root, e))?;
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
            .map_err(|e| LabError::io(&path, format!("not a pdt plan of this version: {e}")))
    }
}

/// `[model]`, `[train]` and `[cql]` as the jobs will read them: a typo fails here, not in every
/// job an hour later.
fn check_sections(file: &ExperimentFile) -> std::result::Result<(), Invalid> {
    let doc = |sections: &[(&str, &Option<toml::Table>)]| {
        let mut t = toml::Table::new();
        for (name, section) in sections {
            if let Some(s) = section {
                t.insert(name.to_string(), toml::Value::Table(s.clone()));
            }
        }
        toml::Value::Table(t)
    };
    let unread = |section: &'static str| {
        move |e: toml::de::Error| Invalid::Section {
            section,
            detail: e.message().to_string(),
        }
    };
    let transformer: pdt_train::TrainConfig =
        doc(&[("model", &file.model), ("train", &file.train)])
            .try_into()
            .map_err(unread("[model] / [train]"))?;
    transformer.validate()?;
    let _: pdt_rl::RlConfig = doc(&[("cql", &file.cql)])
        .try_into()
        .map_err(unread("[cql]"))?;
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
fn dataset_ref(arg: &str, base: &Path) -> std::result::Result<DatasetRef, Invalid> {
    use pdt_collect::registry;
    if let Some(entry) = registry::find(arg)? {
        let root = registry::datasets_dir();
        return Ok(DatasetRef {
            arg: arg.into(),
            name: entry.name.clone(),
            build: entry.built(&root).is_none(),
            paper: entry.regenerates.clone(),
        });
    }
    let given = Path::new(arg);
    let found = [base.join(given), given.to_path_buf()]
        .into_iter()
        .find(|p| p.join("manifest.json").is_file());
    // A D4RL name that is no directory here was a registry name once: the error names the new one.
    if found.is_none() && registry::regenerating(arg)?.is_some() {
        registry::get(arg)?;
    }
    let path = found.ok_or_else(|| Invalid::UnknownDataset {
        arg: arg.into(),
        names: registry::entries()
            .map(|es| es.iter().map(|e| e.name.clone()).collect::<Vec<_>>())
            .unwrap_or_default()
            .join(", "),
    })?;
    let path = path.canonicalize().unwrap_or(path);
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or(arg)
        .to_string();
    Ok(DatasetRef {
        arg: path.display().to_string(),
        paper: Some(name.clone()),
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
    use std::collections::BTreeSet;

    use super::*;

    fn file(text: &str) -> std::result::Result<Experiment, Box<dyn std::error::Error>> {
        let f: ExperimentFile = toml::from_str(text)?;
        Ok(Experiment::check(f, "t", Path::new("."))?)
    }

    /// A valid file and its plan under `/r`, one thread per job.
    fn planned(text: &str) -> (Experiment, Plan) {
        let x = file(text).expect("a valid file");
        let plan = x.plan(Path::new("/r"), 1).expect("a plan");
        (x, plan)
    }

    /// The one line a file is refused with.
    fn refused(text: &str) -> String {
        file(text).expect_err("refused").to_string()
    }

    const DATA: &str = "datasets = [\"pdt/hopper-medium-v0\"]\n";

    #[test]
    fn unknown_keys_methods_and_labels_are_refused_with_the_valid_ones() {
        let e = refused(&format!("{DATA}methods = [\"pdt\", \"td3\"]"));
        assert!(
            e.contains("unknown method `td3`") && e.contains("cql-bc"),
            "{e}"
        );
        let e = refused(&format!("{DATA}methods = [\"pdt\"]\nepochs = 3"));
        assert!(e.contains("unknown field `epochs`"), "{e}");
        let e = refused(&format!("{DATA}methods = [\"pdt\"]\nlabels = [\"many\"]"));
        assert!(e.contains("invalid subset 'many'"), "{e}");
        let e = refused(&format!(
            "{DATA}methods = [\"pdt\"]\n[model]\nembed_dimm = 8"
        ));
        assert!(e.contains("[model]") && e.contains("embed_dimm"), "{e}");
        let e = refused(&format!("{DATA}methods = [\"cql\"]\n[cql]\nalpha = 8"));
        assert!(e.contains("[cql]") && e.contains("alpha"), "{e}");
        let e = refused(&format!("{DATA}methods = [\"pdt\"]\n[model]\nn_layer = 0"));
        assert!(e.contains("model.n_layer"), "{e}");
        let e = refused("datasets = [\"pdt/hopper-medium-v9\"]\nmethods = [\"pdt\"]");
        assert!(
            e.contains("pdt/hopper-medium-v0") && e.contains("pdt/maze2d-large-v0"),
            "{e}"
        );
        // D4RL's name, once the registry's: one line naming pdt's.
        let e = refused("datasets = [\"hopper-medium-v2\"]\nmethods = [\"pdt\"]");
        assert!(
            e.contains("pdt/hopper-medium-v0") && e.contains("D4RL"),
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
            (2, 6, 3)
        );
        // 2 datasets x 3 seeds x (pre-training + bc + 5 methods x 3 label sizes)
        let plan = x.plan(Path::new("/r"), 1).expect("a plan");
        let built = x.datasets.iter().filter(|d| d.build).count();
        assert_eq!(plan.jobs.len() - built, 2 * 3 * (1 + 1 + 5 * 3));
    }

    #[test]
    fn a_dataset_given_twice_is_one() {
        let x = file(
            "datasets = [\"pdt/hopper-medium-v0\", \"pdt/hopper-medium-v0\"]\nmethods = [\"dt\"]",
        )
        .expect("a valid file");
        assert_eq!(x.datasets.len(), 1);
    }

    #[test]
    fn one_pretraining_serves_every_label_size_and_freeze_variant() {
        let (x, plan) = planned(&format!(
            "{DATA}methods = [\"pdt\", \"pdt-freeze-attn\", \"pdt-no-mask\", \"dt\", \"bc\", \"cql\"]\nlabels = [10, \"all\"]\nseeds = [0, 1]"
        ));
        let ids: Vec<&str> = plan.jobs.iter().map(|j| j.id.as_str()).collect();
        let pretrains = plan
            .jobs
            .iter()
            .filter(|j| matches!(j.job, Job::Pretrain(_)))
            .count();
        // Per seed: masked and unmasked pre-training.
        assert_eq!(pretrains, 4, "{ids:?}");
        let ft = plan
            .jobs
            .iter()
            .find(|j| j.id == "pdt-freeze-attn-pdt-hopper-medium-v0-lall-s1")
            .expect("the job");
        assert_eq!(ft.deps, ["pretrain-pdt-hopper-medium-v0-s1"]);
        let Job::Finetune(t) = &ft.job else {
            panic!("{:?}", ft.job)
        };
        assert_eq!(t.config.finetune.trajectories, pdt_data::Subset::All);
        assert_eq!(t.config.finetune.freeze, pdt_train::Freeze::Attention);
        assert_eq!(
            t.checkpoint.as_deref(),
            Some(Path::new("pretrain-pdt-hopper-medium-v0-s1/ckpt.mpk"))
        );
        let nm = plan
            .jobs
            .iter()
            .find(|j| j.id == "pdt-no-mask-pdt-hopper-medium-v0-l10-s0")
            .expect("the job");
        assert_eq!(nm.deps, ["pretrain-no-mask-pdt-hopper-medium-v0-s0"]);
        // BC: once per seed, on the pool, scored by the protocol as every method is.
        let bc = plan
            .jobs
            .iter()
            .find(|j| j.id == "bc-pdt-hopper-medium-v0-s0")
            .expect("bc");
        assert_eq!(bc.cell.as_ref().map(|c| c.labels), Some(None));
        assert!(matches!(bc.job, Job::Bc(_)));
        // Ordered: every dependency comes first.
        for (i, j) in plan.jobs.iter().enumerate() {
            for d in &j.deps {
                assert!(ids[..i].contains(&d.as_str()), "{} before {d}", j.id);
            }
        }
        // 2 seeds x (2 pretrain + 3 fine-tune methods x 2 + dt x 2 + bc on the pool + cql x 2)
        assert_eq!(
            plan.jobs.len() - usize::from(x.datasets[0].build),
            2 * (2 + 6 + 2 + 1 + 2)
        );
    }

    /// A scored job's protocol.
    fn protocol(job: &Job) -> &pdt_job::Protocol {
        job.protocol().expect("a training job")
    }

    #[test]
    fn every_method_is_scored_by_one_protocol() {
        let (_, plan) = planned(&format!(
            "{DATA}methods = [\"pdt\", \"pdt-joint\", \"dt\", \"bc\", \"cql\"]\nlabels = [10]\nseeds = [0]\n[budget]\npretrain_steps = 1000\nbc_steps = 2000\nepochs = 10\nsteps_per_epoch = 50\neval_episodes = 10"
        ));
        let scored: Vec<&Node> = plan.jobs.iter().filter(|j| j.cell.is_some()).collect();
        assert_eq!(scored.len(), 5);
        for j in scored {
            let p = protocol(&j.job);
            assert_eq!(p.epochs.map(|e| e.count), Some(10), "{}", j.id);
            assert_eq!(p.eval.episodes, 10, "{}", j.id);
        }
        let bc = plan.jobs.iter().find(|j| j.id.starts_with("bc-")).unwrap();
        assert_eq!(protocol(&bc.job).epochs.map(|e| e.steps), Some(200));
        let Job::Bc(t) = &bc.job else { panic!() };
        assert_eq!(t.config.train.steps, 2000, "epochs x steps per epoch");
    }

    /// A job's (training seed, labelled subset's seed) as its config will read them.
    fn seeds(job: &Job) -> (u64, Option<u64>) {
        match job {
            Job::Pretrain(t) | Job::Bc(t) => (t.config.train.seed, None),
            Job::Finetune(t) | Job::Dt(t) => {
                (t.config.train.seed, Some(t.config.finetune.subset_seed))
            }
            Job::Cql(r) | Job::CqlBc(r) => (r.config.train.seed, Some(r.config.train.subset_seed)),
            other => panic!("{other:?} is not trained"),
        }
    }

    #[test]
    fn each_seed_seeds_subset_pretraining_training_and_evaluation_independently() {
        let (x, plan) = planned(&format!(
            "{DATA}methods = [\"pdt\", \"pdt-joint\", \"dt\", \"bc\", \"cql\", \"cql-bc\"]\nlabels = [10, \"all\"]\nseeds = [0, 1, 2]"
        ));
        let mut streams = BTreeSet::new();
        for &seed in &x.seeds {
            let of_seed = || {
                plan.jobs
                    .iter()
                    .filter(move |j| j.id.ends_with(&format!("-s{seed}")))
            };
            let pretrain: Vec<u64> = of_seed()
                .filter(|j| matches!(j.job, Job::Pretrain(_)))
                .map(|j| seeds(&j.job).0)
                .collect();
            let scored: Vec<&Node> = of_seed().filter(|j| j.cell.is_some()).collect();
            assert_eq!(scored.len(), 1 + 5 * 2);
            let train: BTreeSet<u64> = scored.iter().map(|j| seeds(&j.job).0).collect();
            let subset: BTreeSet<u64> = scored.iter().filter_map(|j| seeds(&j.job).1).collect();
            let eval: BTreeSet<Option<u64>> =
                scored.iter().map(|j| protocol(&j.job).seed).collect();
            // One of each per seed: every method sees the same labels and evaluation starts.
            assert_eq!(
                (pretrain.len(), train.len(), subset.len(), eval.len()),
                (1, 1, 1, 1)
            );
            let eval = eval
                .into_iter()
                .next()
                .flatten()
                .expect("an evaluation seed");
            for s in [
                pretrain[0],
                *train.first().unwrap(),
                *subset.first().unwrap(),
                eval,
            ] {
                assert!(streams.insert(s), "seed {seed}: stream seed {s} used twice");
            }
        }
        assert_eq!(streams.len(), 3 * 4);
        let e = refused(&format!(
            "{DATA}methods = [\"dt\"]\nseeds = [0, {}]",
            MAX_SEED + 1
        ));
        assert!(
            e.contains("seeds") && e.contains(&MAX_SEED.to_string()),
            "{e}"
        );
    }

    #[test]
    fn a_label_size_can_have_steps_per_epoch_of_its_own() {
        let budget = "[budget]\nepochs = 10\nsteps_per_epoch = 50\ncql_steps_per_epoch = 70";
        let methods = "methods = [\"pdt\", \"dt\", \"cql\"]\nlabels = [10, \"all\"]\nseeds = [0]";
        let steps = |extra: &str| {
            let (_, plan) = planned(&format!("{DATA}{methods}\n{budget}\n{extra}"));
            let mut by_id = BTreeMap::new();
            for n in plan.jobs.iter().filter(|n| n.cell.is_some()) {
                let key =
                    n.id.split("-pdt-hopper-medium-v0-")
                        .collect::<Vec<_>>()
                        .join(" ");
                by_id.insert(key, protocol(&n.job).epochs.map(|e| (e.count, e.steps)));
            }
            by_id
        };
        let all = steps("[budget.for_labels.all]\nsteps_per_epoch = 200");
        assert_eq!(all["pdt l10-s0"], Some((10, 50)));
        assert_eq!(all["pdt lall-s0"], Some((10, 200)));
        assert_eq!(all["dt lall-s0"], Some((10, 200)));
        assert_eq!(all["cql l10-s0"], Some((10, 70)));
        assert_eq!(
            all["cql lall-s0"],
            Some((10, 70)),
            "the file's CQL steps, not the size's"
        );
        let cql = steps("[budget.for_labels.all]\ncql_steps_per_epoch = 300");
        assert_eq!(
            (cql["pdt lall-s0"], cql["cql lall-s0"]),
            (Some((10, 50)), Some((10, 300)))
        );
        let e = refused(&format!(
            "{DATA}{methods}\n[budget.for_labels.25]\nsteps_per_epoch = 9"
        ));
        assert!(e.contains("budget.for_labels.25"), "{e}");
        let e = refused(&format!(
            "{DATA}{methods}\n[budget.for_labels.10]\nsteps_per_epoch = 0"
        ));
        assert!(e.contains("at least 1"), "{e}");
        let e = refused(&format!(
            "{DATA}{methods}\n[budget.for_labels.10]\nstep = 9"
        ));
        assert!(e.contains("unknown field `step`"), "{e}");
    }

    #[test]
    fn pdt_joint_fine_tunes_with_eq_2s_joint_gradient_from_the_shared_pretraining() {
        let (_, plan) = planned(&format!(
            "{DATA}methods = [\"pdt\", \"pdt-joint\"]\nlabels = [10]\nseeds = [0]"
        ));
        let job = |id: &str| plan.jobs.iter().find(|j| j.id == id).expect(id);
        let joint = job("pdt-joint-pdt-hopper-medium-v0-l10-s0");
        let pdt = job("pdt-pdt-hopper-medium-v0-l10-s0");
        assert_eq!(joint.deps, pdt.deps, "one pre-training serves both");
        let finetune = |n: &Node| match &n.job {
            Job::Finetune(t) => t.config.finetune.clone(),
            other => panic!("{other:?}"),
        };
        assert_eq!(finetune(joint).rtg_gradient, pdt_train::RtgGradient::Joint);
        assert_eq!(finetune(joint).rtg_weight, PDT_JOINT_RTG_WEIGHT);
        assert_eq!(
            finetune(pdt),
            pdt_train::FinetuneSection {
                trajectories: pdt_data::Subset::Count(10),
                ..pdt_train::FinetuneSection::default()
            },
            "the defaults"
        );
    }

    #[test]
    fn the_dt_target_reaches_every_transformer_job_that_reads_returns() {
        let (_, plan) = planned(&format!(
            "{DATA}methods = [\"dt\", \"pdt-no-rtg-head\"]\ndt_target = \"chen\""
        ));
        for node in &plan.jobs {
            if let Job::Pretrain(t) | Job::Finetune(t) | Job::Dt(t) = &node.job {
                assert_eq!(t.config.finetune.dt_target, DtTarget::Chen, "{}", node.id);
            }
        }
        let e = refused(&format!("{DATA}methods = [\"dt\"]\ndt_target = \"best\""));
        assert!(e.contains("labelled-best"), "{e}");
    }

    #[test]
    fn every_preset_but_smoke_scores_the_last_five_of_at_least_ten_epochs_of_ten_episodes() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../experiments");
        let mut seen = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_none_or(|e| e != "toml") {
                continue;
            }
            let f: ExperimentFile = toml::from_str(&std::fs::read_to_string(&path).unwrap())
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            seen += 1;
            for d in &f.datasets {
                assert!(
                    pdt_collect::registry::regenerating(d).unwrap().is_none(),
                    "{}: {d} is D4RL's name",
                    path.display()
                );
            }
            if path.file_stem().is_some_and(|s| s == "smoke") {
                continue;
            }
            let b = &f.budget;
            assert!(b.epochs >= 10, "{}: {} epochs", path.display(), b.epochs);
            assert_eq!(b.eval_episodes, 10, "{}", path.display());
            // Where PDT meets the baselines, Eq. 2 as written stands beside pdt's default.
            let has = |m: &str| f.methods.iter().any(|x| x.name() == m);
            if has("pdt") && has("dt") {
                assert!(has("pdt-joint"), "{}: pdt-joint beside pdt", path.display());
            }
        }
        assert!(seen >= 6);
    }
}
