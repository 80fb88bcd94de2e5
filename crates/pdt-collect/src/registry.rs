//! The datasets the paper uses, by name. `datasets/registry.toml` (compiled in) gives each its
//! recipe; [`build`] collects and converts one into the datasets cache ([`datasets_dir`]), and
//! [`resolve`] turns a registry name, given where a dataset directory is expected, into the
//! directory it was built in.
//!
//! Registry datasets are pdt's regenerations, named in pdt's own namespace and version
//! (`pdt/hopper-medium-v0`) so that no table of them can pass for one of D4RL's files; an
//! entry's `regenerates` names the D4RL dataset it imitates, and that old name, asked for, gets
//! one line naming the new one ([`get`], [`resolve`]).
//!
//! In the cache, dataset `NAME` is three entries: `NAME.hdf5` (the collected D4RL file),
//! `NAME/` (the converted pdt dataset, what `--data` takes) and `NAME.json` (the build's
//! report); `pdt/hopper-medium-v0`'s live in the cache's `pdt/` directory. A build resumes where an interrupted one stopped: trained behaviour policies are
//! cached (ARS runs, SAC run directories), the HDF5 file is written atomically and kept with its
//! collection summary, and the converted directory is made from a complete HDF5 file only.

use std::path::{Path, PathBuf};
use std::sync::LazyLock;
use std::time::Instant;

use pdt_data::kitchen::KitchenReward;
use pdt_data::{Cancel, ConvertOptions, EnvId, Progress};
use pdt_env::EnvName;
use serde::{Deserialize, Serialize};

use crate::collect::Quality;
use crate::dataset::{self, Behaviour, CollectObserver, CollectRequest, CollectSummary};
use crate::error::{CollectError, RegistryError, Result};
use crate::sac::SacPolicies;

const REGISTRY: &str = include_str!("../../../datasets/registry.toml");

/// The SAC behaviour policies shipped in `datasets/policies/`, by file name.
const SHIPPED: &[(&str, &[u8])] = &[
    (
        "halfcheetah-sac-seed0.mpk",
        include_bytes!("../../../datasets/policies/halfcheetah-sac-seed0.mpk"),
    ),
    (
        "walker2d-sac-seed0.mpk",
        include_bytes!("../../../datasets/policies/walker2d-sac-seed0.mpk"),
    ),
];

/// Evaluation episodes of each behaviour policy in a build's report (deterministic actions).
pub const EVAL_EPISODES: usize = 10;

/// One registry dataset: its name and recipe.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Entry {
    /// `pdt/NAME-vN`: pdt's namespace, pdt's version.
    pub name: String,
    /// The D4RL dataset this one regenerates (`hopper-medium-v2`): the paper's numbers for it
    /// are the ones to read beside ours. Never serialized, so no listing of pdt's data (`pdt
    /// datasets list --json`) carries a D4RL name.
    #[serde(default, skip_serializing)]
    pub regenerates: Option<String>,
    pub env: EnvId,
    /// D4RL's quality; `None` is maze2d's waypoint controller, which the registry writes as
    /// D4RL's files do, `waypoint-controller`.
    #[serde(with = "quality_field")]
    pub quality: Option<Quality>,
    /// `ars` (the default) or `sac` (locomotion).
    #[serde(default)]
    pub behaviour: Option<Behaviour>,
    pub seed: u64,
    /// The dataset's size; medium-replay without it keeps the whole replay.
    #[serde(default)]
    pub transitions: Option<u64>,
    #[serde(default)]
    pub budget_steps: Option<u64>,
    #[serde(default)]
    pub sac_steps: Option<u64>,
    /// Kitchen: the labelling rule of the rewards (default `ordered`, the paper's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kitchen_reward: Option<KitchenReward>,
    /// A file of [`SHIPPED`] holding the SAC policies.
    #[serde(default)]
    pub policies: Option<String>,
    /// The built D4RL HDF5 file's sha256.
    #[serde(default)]
    pub sha256: Option<String>,
    /// What the build took here, its behaviour policies already trained.
    #[serde(default)]
    pub build_seconds: Option<f64>,
}

/// What D4RL's maze2d files record as their quality.
const WAYPOINT_CONTROLLER: &str = "waypoint-controller";

/// An entry's `quality`: a [`Quality`]'s name, or [`WAYPOINT_CONTROLLER`] for `None`.
mod quality_field {
    use serde::{Deserialize, Deserializer, Serializer};

    use super::{Quality, WAYPOINT_CONTROLLER};

    pub fn serialize<S: Serializer>(q: &Option<Quality>, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(q.map_or(WAYPOINT_CONTROLLER, Quality::name))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Quality>, D::Error> {
        let name = String::deserialize(d)?;
        if name == WAYPOINT_CONTROLLER {
            return Ok(None);
        }
        name.parse().map(Some).map_err(serde::de::Error::custom)
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Registry {
    dataset: Vec<Entry>,
}

static ENTRIES: LazyLock<std::result::Result<Vec<Entry>, RegistryError>> = LazyLock::new(|| {
    let reg: Registry = toml::from_str(REGISTRY).map_err(RegistryError::Toml)?;
    for e in &reg.dataset {
        if !e.name.starts_with(NAMESPACE) || e.name[NAMESPACE.len()..].contains('/') {
            return Err(RegistryError::Name {
                name: e.name.clone(),
            });
        }
        e.request(None, PathBuf::new(), Cancel::default())
            .map_err(|err| RegistryError::Recipe {
                name: e.name.clone(),
                err: Box::new(err),
            })?;
    }
    Ok(reg.dataset)
});

/// Every registry dataset, in the registry's order.
pub fn entries() -> Result<&'static [Entry]> {
    ENTRIES.as_deref().map_err(|e| CollectError::Registry {
        detail: format!("datasets/registry.toml does not read: {e}"),
    })
}

/// The namespace of every registry name.
pub const NAMESPACE: &str = "pdt/";

/// The registry dataset called `name`, if there is one.
pub fn find(name: &str) -> Result<Option<&'static Entry>> {
    Ok(entries()?.iter().find(|e| e.name == name))
}

/// The registry dataset that regenerates the D4RL dataset `d4rl_name`: what a registry name
/// of old (pdt's datasets once carried D4RL's names) now is.
pub fn regenerating(d4rl_name: &str) -> Result<Option<&'static Entry>> {
    Ok(entries()?
        .iter()
        .find(|e| e.regenerates.as_deref() == Some(d4rl_name)))
}

/// The one line for a D4RL name asked of the registry.
fn renamed(old: &str, entry: &Entry) -> CollectError {
    CollectError::Registry {
        detail: format!(
            "{old} is D4RL's name; pdt's regeneration of it is {} (`pdt datasets build {}`), and a \
             real D4RL file keeps its name through `pdt convert`",
            entry.name, entry.name
        ),
    }
}

/// The registry dataset called `name`, or an error naming the new name of an old one, or
/// listing the names.
pub fn get(name: &str) -> Result<&'static Entry> {
    if let Some(entry) = regenerating(name)? {
        return Err(renamed(name, entry));
    }
    find(name)?.ok_or_else(|| {
        let names: Vec<&str> = entries()
            .map(|es| es.iter().map(|e| e.name.as_str()).collect())
            .unwrap_or_default();
        CollectError::Registry {
            detail: format!(
                "no dataset {name:?} in the registry; it has {}",
                names.join(", ")
            ),
        }
    })
}

/// `$PDT_DATASETS_DIR`, else `$XDG_CACHE_HOME/pdt/datasets`, else `~/.cache/pdt/datasets`.
pub fn datasets_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("PDT_DATASETS_DIR") {
        return PathBuf::from(dir);
    }
    dataset::cache_base().join("datasets")
}

/// `arg` as given when it names an existing path; the built directory when it is a registry
/// name; an error saying how to build it when it is a registry name not built yet.
pub fn resolve(arg: &Path) -> Result<PathBuf> {
    resolve_in(arg, &datasets_dir())
}

/// [`resolve`] against the cache at `root`.
pub fn resolve_in(arg: &Path, root: &Path) -> Result<PathBuf> {
    if arg.exists() {
        return Ok(arg.to_path_buf());
    }
    if let Some(entry) = arg.to_str().map(regenerating).transpose()?.flatten() {
        return Err(renamed(&arg.display().to_string(), entry));
    }
    let Some(entry) = arg.to_str().map(find).transpose()?.flatten() else {
        return Ok(arg.to_path_buf());
    };
    built_entry_dir(entry, root)
}

/// Where registry dataset `name` is built under `root`, or the one-line error `--data NAME`
/// gives when it is not built (how to build it, and what that costs).
pub fn built_dir(name: &str, root: &Path) -> Result<PathBuf> {
    built_entry_dir(get(name)?, root)
}

fn built_entry_dir(entry: &Entry, root: &Path) -> Result<PathBuf> {
    if entry.built(root).is_some() {
        return Ok(entry.dir(root));
    }
    let cost = entry
        .build_seconds
        .map(|s| format!(" (about {} here)", human_duration(s)))
        .unwrap_or_default();
    Err(CollectError::Registry {
        detail: format!(
            "{} is a registry dataset not built in {} yet: run `pdt datasets build {}`{cost}",
            entry.name,
            root.display(),
            entry.name
        ),
    })
}

/// `pdt datasets list --json`'s rows: each entry's recipe, `built` (its build report, or
/// null) and `path` under `root`.
pub fn listing(root: &Path) -> Result<Vec<serde_json::Value>> {
    Ok(entries()?
        .iter()
        .map(|e| {
            let mut v = serde_json::to_value(e).unwrap_or_default();
            v["built"] = e.built(root).map(|r| serde_json::json!(r)).into();
            v["path"] = e.dir(root).display().to_string().into();
            v
        })
        .collect())
}

/// "40 s", "12 min", "2.5 h".
pub fn human_duration(seconds: f64) -> String {
    if seconds < 90.0 {
        format!("{seconds:.0} s")
    } else if seconds < 5400.0 {
        format!("{:.0} min", seconds / 60.0)
    } else {
        format!("{:.1} h", seconds / 3600.0)
    }
}

impl Entry {
    pub fn env_name(&self) -> Result<EnvName> {
        Ok(EnvName::parse(self.env.name())?)
    }

    /// The quality's name as the registry writes it (`medium`, `waypoint-controller`).
    pub fn quality_name(&self) -> &'static str {
        self.quality.map_or(WAYPOINT_CONTROLLER, Quality::name)
    }

    /// The converted dataset's directory under `root`.
    pub fn dir(&self, root: &Path) -> PathBuf {
        root.join(&self.name)
    }

    pub fn hdf5(&self, root: &Path) -> PathBuf {
        root.join(format!("{}.hdf5", self.name))
    }

    fn report_path(&self, root: &Path) -> PathBuf {
        root.join(format!("{}.json", self.name))
    }

    /// The collection summary kept beside the HDF5 file until the build's report replaces it.
    fn collected_path(&self, root: &Path) -> PathBuf {
        root.join(format!("{}.collected.json", self.name))
    }

    /// The report of a finished build under `root`.
    pub fn built(&self, root: &Path) -> Option<BuildReport> {
        if !self.dir(root).join(pdt_data::MANIFEST).is_file() {
            return None;
        }
        let text = std::fs::read_to_string(self.report_path(root)).ok()?;
        serde_json::from_str(&text).ok()
    }

    /// The collection this entry's recipe asks for, `transitions` overriding its size.
    pub fn request(
        &self,
        transitions: Option<u64>,
        policy_cache: PathBuf,
        cancel: Cancel,
    ) -> Result<CollectRequest> {
        let env = self.env_name()?;
        let bad = |what: String| CollectError::Registry {
            detail: format!("{}: {what}", self.name),
        };
        // maze2d's waypoint controller takes no quality; the request's is unused.
        let quality = match (env.is_maze(), self.quality) {
            (true, None) => Quality::Medium,
            (false, Some(q)) => q,
            _ => {
                return Err(bad(format!(
                    "quality {:?} is not one {} has",
                    self.quality_name(),
                    self.env
                )));
            }
        };
        let behaviour = self.behaviour.unwrap_or_default();
        let sac_policies = match &self.policies {
            Some(file) => {
                let bytes = SHIPPED
                    .iter()
                    .find(|(n, _)| n == file)
                    .map(|(_, b)| *b)
                    .ok_or_else(|| bad(format!("no shipped policies {file:?}")))?;
                let origin = Path::new("datasets/policies").join(file);
                Some(SacPolicies::from_bytes(bytes, &origin)?)
            }
            None => None,
        };
        let transitions = transitions.or(self.transitions);
        let maze = env.is_maze();
        Ok(CollectRequest {
            env,
            behaviour,
            sac_steps: self.sac_steps,
            quality,
            episodes: None,
            steps: if maze { transitions } else { None },
            transitions: if maze { None } else { transitions },
            sac_policies,
            seed: self.seed,
            action_noise: 0.1,
            kitchen_reward: self.kitchen_reward.unwrap_or_default(),
            budget_steps: self.budget_steps,
            policy_cache,
            cancel,
        })
    }
}

/// What a build produced (`NAME.json` in the cache; `pdt datasets build --json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BuildReport {
    pub name: String,
    /// The converted dataset (what `--data` takes).
    pub path: PathBuf,
    pub hdf5: PathBuf,
    /// The HDF5 file's sha256.
    pub sha256: String,
    /// Whether it is the registry's (absent when the registry has none or the size was changed).
    pub sha256_matches: Option<bool>,
    /// Built with another size than the registry's.
    pub resized: bool,
    /// The HDF5 file and the converted directory together.
    pub bytes: u64,
    /// Collection and conversion; cached behaviour policies cost nothing here.
    pub seconds: f64,
    pub collect: CollectSummary,
    /// The behaviour policies, evaluated ([`EVAL_EPISODES`] deterministic episodes each).
    pub policy_eval: Option<PolicyEval>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PolicyEval {
    pub episodes: usize,
    pub medium: f64,
    pub expert: f64,
    pub medium_normalized: f64,
    pub expert_normalized: f64,
}

/// Where and how to build.
#[derive(Clone, Debug)]
pub struct BuildOptions {
    /// The datasets cache ([`datasets_dir`]).
    pub root: PathBuf,
    /// Where ARS runs and SAC run directories are kept.
    pub policy_cache: PathBuf,
    /// Another size than the registry's (tests, quick looks).
    pub transitions: Option<u64>,
    /// Build again even when built.
    pub force: bool,
    pub cancel: Cancel,
}

/// What a build is doing (the CLI's bars).
pub trait BuildObserver: Sync {
    /// Collection's observer (ARS and SAC training).
    fn collecting(&self, _entry: &Entry) -> &dyn CollectObserver;
    /// Conversion's progress.
    fn converting(&self, _entry: &Entry) -> &dyn Progress;
    /// A build finished, or was found built.
    fn done(&self, _report: &BuildReport, _was_built: bool) {}
}

/// Nothing shown.
impl BuildObserver for () {
    fn collecting(&self, _entry: &Entry) -> &dyn CollectObserver {
        &()
    }

    fn converting(&self, _entry: &Entry) -> &dyn Progress {
        &()
    }
}

fn cache_err(path: &Path, e: impl std::fmt::Display) -> CollectError {
    CollectError::Cache {
        path: path.to_path_buf(),
        detail: e.to_string(),
    }
}

/// Builds `entry` into `opts.root` (or returns the finished build's report).
pub fn build(
    entry: &Entry,
    opts: &BuildOptions,
    observer: &dyn BuildObserver,
) -> Result<BuildReport> {
    let root = &opts.root;
    let resized = opts
        .transitions
        .is_some_and(|n| Some(n) != entry.transitions);
    if let Some(found) = found_built(entry, opts, resized, observer) {
        return found;
    }
    // Held to the end: a second build of this entry into this cache is refused while one
    // runs, and one that starts after it ends finds it built (so the check is made again).
    let _lock = BuildLock::take(root, entry)?;
    if let Some(found) = found_built(entry, opts, resized, observer) {
        return found;
    }
    let started = Instant::now();
    let (hdf5, collected) = (entry.hdf5(root), entry.collected_path(root));
    // A complete HDF5 file with its summary is the collection done (an earlier build stopped
    // while converting); anything else is collected again.
    let kept = (!opts.force && hdf5.is_file())
        .then(|| std::fs::read_to_string(&collected).ok())
        .flatten()
        .and_then(|text| serde_json::from_str::<KeptCollection>(&text).ok())
        .filter(|k| k.transitions == opts.transitions);
    let env = entry.env_name()?;
    let (summary, policy_eval) = match kept {
        Some(k) => (k.summary, k.policy_eval),
        None => {
            let req = entry.request(
                opts.transitions,
                opts.policy_cache.clone(),
                opts.cancel.clone(),
            )?;
            let c = dataset::collect(&req, observer.collecting(entry))?;
            let policy_eval = match &c.policies {
                Some(p) => {
                    let r = p.evaluate(env, EVAL_EPISODES, entry.seed ^ 0xE7A1)?;
                    let norm = |x| env.id.reference().normalize(x);
                    Some(PolicyEval {
                        episodes: EVAL_EPISODES,
                        medium: r.medium,
                        expert: r.expert,
                        medium_normalized: norm(r.medium),
                        expert_normalized: norm(r.expert),
                    })
                }
                None => None,
            };
            pdt_data::write_d4rl_atomic(&hdf5, &c.file, pdt_data::WriteOptions::default(), true)?;
            let k = KeptCollection {
                transitions: opts.transitions,
                summary: c.summary,
                policy_eval,
            };
            let text = serde_json::to_string_pretty(&k).map_err(|e| cache_err(&collected, e))?;
            pdt_data::write_atomic(&collected, text.as_bytes())?;
            (k.summary, k.policy_eval)
        }
    };
    let dir = entry.dir(root);
    let copts = ConvertOptions {
        force: true,
        cancel: opts.cancel.clone(),
        kitchen_reward: entry.kitchen_reward,
        ..ConvertOptions::new(env.id)
    };
    let report = pdt_data::convert(&hdf5, &dir, &copts, observer.converting(entry))?;
    let sha256 = report.manifest.source_sha256.clone();
    let sha256_matches = match (&entry.sha256, resized) {
        (Some(want), false) => Some(*want == sha256),
        _ => None,
    };
    let report = BuildReport {
        name: entry.name.clone(),
        path: dir,
        hdf5,
        sha256,
        sha256_matches,
        resized,
        bytes: report.source_bytes + report.output_bytes,
        seconds: started.elapsed().as_secs_f64(),
        collect: summary,
        policy_eval,
    };
    let path = entry.report_path(root);
    let text = serde_json::to_string_pretty(&report).map_err(|e| cache_err(&path, e))?;
    pdt_data::write_atomic(&path, text.as_bytes())?;
    // The report holds the summary now; a missing file only means collecting again.
    let _ = std::fs::remove_file(&collected);
    observer.done(&report, false);
    Ok(report)
}

/// The finished build of `entry` in the cache, when there is one and `opts` do not ask for
/// another (`--force`, another size: an error).
fn found_built(
    entry: &Entry,
    opts: &BuildOptions,
    resized: bool,
    observer: &dyn BuildObserver,
) -> Option<Result<BuildReport>> {
    if opts.force {
        return None;
    }
    let report = entry.built(&opts.root)?;
    if report.resized == resized
        && (!resized || Some(report.collect.transitions as u64) == opts.transitions)
    {
        observer.done(&report, true);
        return Some(Ok(report));
    }
    Some(Err(CollectError::Registry {
        detail: format!(
            "{} is built in {} with {} transitions; use --force to build it again",
            entry.name,
            opts.root.display(),
            report.collect.transitions
        ),
    }))
}

/// `.NAME.lock` in the cache, locked while a build of NAME runs there.
struct BuildLock {
    _file: std::fs::File,
}

impl BuildLock {
    fn take(root: &Path, entry: &Entry) -> Result<BuildLock> {
        let name = &entry.name;
        // Beside the dataset's directory: `pdt/NAME`'s is `pdt/.NAME.lock`.
        let dir = entry.dir(root);
        let parent = dir.parent().unwrap_or(root);
        std::fs::create_dir_all(parent).map_err(|e| cache_err(parent, e))?;
        let file = dir.file_name().map(|f| f.to_string_lossy().into_owned());
        let lock = parent.join(format!(".{}.lock", file.unwrap_or_default()));
        match pdt_data::lock_file(&lock)? {
            Some(file) => Ok(BuildLock { _file: file }),
            None => Err(CollectError::Busy {
                name: name.to_string(),
                root: root.to_path_buf(),
            }),
        }
    }
}

/// `NAME.collected.json`: a finished collection, so a build stopped later does not collect again.
#[derive(Serialize, Deserialize)]
struct KeptCollection {
    transitions: Option<u64>,
    summary: CollectSummary,
    policy_eval: Option<PolicyEval>,
}

/// Builds `entries` on `jobs` threads. Datasets of one robot share its behaviour policies and
/// build one after another, so `jobs` beyond the number of robots adds nothing; the data does
/// not depend on `jobs`. Each result is in `entries`' order.
pub fn build_all(
    entries: &[&Entry],
    opts: &BuildOptions,
    jobs: usize,
    observer: &dyn BuildObserver,
) -> Vec<Result<BuildReport>> {
    let mut groups: Vec<(EnvId, Vec<usize>)> = Vec::new();
    for (i, e) in entries.iter().enumerate() {
        match groups.iter_mut().find(|(env, _)| *env == e.env) {
            Some((_, members)) => members.push(i),
            None => groups.push((e.env, vec![i])),
        }
    }
    let results: std::sync::Mutex<Vec<Option<Result<BuildReport>>>> =
        std::sync::Mutex::new((0..entries.len()).map(|_| None).collect());
    let next = std::sync::atomic::AtomicUsize::new(0);
    std::thread::scope(|s| {
        for _ in 0..jobs.clamp(1, groups.len().max(1)) {
            s.spawn(|| {
                loop {
                    let g = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    let Some((_, members)) = groups.get(g) else {
                        break;
                    };
                    for &i in members {
                        let r = if opts.cancel.is_cancelled() {
                            Err(CollectError::Registry {
                                detail: format!("{}: not built (stopped)", entries[i].name),
                            })
                        } else {
                            build(entries[i], opts, observer)
                        };
                        if let Ok(mut all) = results.lock() {
                            all[i] = Some(r);
                        }
                    }
                }
            });
        }
    });
    results
        .into_inner()
        .unwrap_or_default()
        .into_iter()
        .map(|r| {
            r.unwrap_or_else(|| {
                Err(CollectError::Registry {
                    detail: "a build thread stopped".into(),
                })
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_registry_reads_and_every_recipe_is_a_request() {
        let all = entries().expect("registry.toml reads");
        assert_eq!(all.len(), 11);
        for e in all {
            let req = e.request(None, PathBuf::new(), Cancel::default()).unwrap();
            assert_eq!(req.seed, e.seed);
            if e.behaviour == Some(Behaviour::Sac) {
                let p = req.sac_policies.expect("SAC datasets ship their policies");
                assert_eq!(p.env, req.env.display(), "{}", e.name);
                assert!(p.expert.eval_return >= p.medium.eval_return);
            }
        }
        let mut names: Vec<&str> = all.iter().map(|e| e.name.as_str()).collect();
        names.dedup();
        assert_eq!(names.len(), all.len(), "names are unique");
    }

    #[test]
    fn an_entry_writes_its_fields_as_the_registry_spells_them() {
        let by = |name: &str| entries().unwrap().iter().find(|e| e.name == name).unwrap();
        let maze = serde_json::to_value(by("pdt/maze2d-large-v0")).unwrap();
        assert_eq!(maze["env"], "maze2d-large");
        assert_eq!(maze["quality"], "waypoint-controller");
        assert!(maze["behaviour"].is_null());
        let cheetah = serde_json::to_value(by("pdt/halfcheetah-medium-replay-v0")).unwrap();
        assert_eq!(cheetah["env"], "halfcheetah");
        assert_eq!(cheetah["quality"], "medium-replay");
        assert_eq!(cheetah["behaviour"], "sac");
        let kitchen = serde_json::to_value(by("pdt/kitchen-partial-v0")).unwrap();
        assert_eq!(kitchen["quality"], "partial");
        assert_eq!(kitchen["kitchen_reward"], "ordered");
        assert!(cheetah.get("kitchen_reward").is_none());
        let back: Entry = serde_json::from_value(cheetah).unwrap();
        assert_eq!(
            (back.env, back.quality, back.behaviour),
            (
                EnvId::Halfcheetah,
                Some(Quality::MediumReplay),
                Some(Behaviour::Sac)
            )
        );
    }

    #[test]
    fn a_name_resolves_only_when_built_and_says_how_to_build_it() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path();
        let err = resolve_in(Path::new("pdt/hopper-medium-v0"), root)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("pdt datasets build pdt/hopper-medium-v0"),
            "{err}"
        );
        // Paths and unknown names pass through for the reader to judge.
        let odd = Path::new("no/such/dir");
        assert_eq!(resolve_in(odd, root).unwrap(), odd);
        assert_eq!(resolve_in(root, root).unwrap(), root);
        let e = get("pdt/hopper-medium-v0").unwrap();
        assert_eq!(e.dir(root), root.join("pdt").join("hopper-medium-v0"));
        assert!(
            get("pdt/hopper-medium-v9")
                .unwrap_err()
                .to_string()
                .contains("pdt/hopper-medium-v0")
        );
        assert!(e.built(dir.path()).is_none());
    }

    #[test]
    fn no_registry_name_is_d4rls_and_the_old_names_name_the_new_ones() {
        for e in entries().unwrap() {
            assert!(e.name.starts_with(NAMESPACE), "{}", e.name);
            let old = e
                .regenerates
                .as_deref()
                .expect("each says what it regenerates");
            assert!(!old.starts_with(NAMESPACE), "{old}");
            for err in [
                get(old).unwrap_err().to_string(),
                resolve_in(Path::new(old), Path::new("/nonexistent"))
                    .unwrap_err()
                    .to_string(),
            ] {
                assert!(err.contains(&e.name) && err.contains("D4RL"), "{err}");
            }
        }
        // A real D4RL dataset directory of that name is the user's, and passes through.
        let dir = tempfile::tempdir().unwrap();
        let mine = dir.path().join("hopper-medium-v2");
        std::fs::create_dir(&mine).unwrap();
        assert_eq!(resolve_in(&mine, dir.path()).unwrap(), mine);
    }
}
