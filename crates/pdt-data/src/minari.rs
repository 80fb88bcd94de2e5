//! Minari datasets, the format that replaced D4RL's downloads (`mujoco/hopper/medium-v0`, ...):
//! a directory whose `data/` holds `main_data.hdf5` (one `episode_N` group per episode:
//! `observations` with T + 1 rows, the last the state the episode ended in; `actions`,
//! `rewards`, `terminations`, `truncations` with T; `infos`) and `metadata.json` (the dataset
//! id, the gymnasium `env_spec`, the spaces, the reference scores).
//!
//! [`read_minari`] maps one onto the D4RL layout pdt converts from: episodes concatenated, each
//! step's next observation kept as `next_observations`, terminations and truncations as
//! `terminals` and `timeouts`, and the dataset id, env spec and reference scores under
//! `metadata/minari`. [`write_minari`] writes a pdt dataset back as one that `minari.load_dataset`
//! loads (h5py's layout and the metadata fields Minari 0.5 writes). Only `Box` observation and
//! action spaces: the locomotion datasets; Minari's maze and kitchen datasets observe dicts.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use hdf5_pure as h5;
use serde_json::{Value, json};

use crate::D4rlFile;
use crate::d4rl::{
    Matrix, Reader, SourceFile, Steps, bool_enum_type, open_hdf5, sha256_files, write_err,
};
use crate::env::EnvId;
use crate::error::{DataError, Result};
use crate::values::{MetaArray, MetaNode, Values};

const DATA_FILE: &str = "main_data.hdf5";
const METADATA_FILE: &str = "metadata.json";

/// What pdt keeps of a Minari dataset's `metadata.json`.
#[derive(Clone, Debug, PartialEq)]
pub struct MinariInfo {
    pub dataset_id: String,
    /// gymnasium's id of the env (`Hopper-v5`).
    pub env_spec_id: String,
    pub env: EnvId,
    pub ref_min_score: Option<f64>,
    pub ref_max_score: Option<f64>,
}

/// The `data/` directory of a Minari dataset at `path` (the dataset's own directory or its
/// `data/`), if it is one.
pub fn minari_data_dir(path: &Path) -> Option<PathBuf> {
    [path.join("data"), path.to_path_buf()]
        .into_iter()
        .find(|d| d.join(METADATA_FILE).is_file() || d.join(DATA_FILE).is_file())
}

fn bad(path: &Path, detail: impl Into<String>) -> DataError {
    DataError::Minari {
        path: path.to_path_buf(),
        detail: detail.into(),
    }
}

fn unwritable(path: &Path, detail: impl Into<String>) -> DataError {
    DataError::MinariWrite {
        path: path.to_path_buf(),
        detail: detail.into(),
    }
}

/// The env a gymnasium id names, for the ids Minari's locomotion datasets use.
fn env_of_spec(id: &str) -> Option<EnvId> {
    let family = id.split("-v").next().unwrap_or(id);
    match family {
        "HalfCheetah" => Some(EnvId::Halfcheetah),
        "Hopper" => Some(EnvId::Hopper),
        "Walker2d" => Some(EnvId::Walker2d),
        "FrankaKitchen" => Some(EnvId::Kitchen),
        _ => None,
    }
}

/// Reads `metadata.json` of the data directory `data`.
pub fn read_minari_info(data: &Path) -> Result<MinariInfo> {
    let path = data.join(METADATA_FILE);
    let text = std::fs::read_to_string(&path).map_err(|e| DataError::io(&path, e))?;
    let meta: Value = serde_json::from_str(&text)
        .map_err(|e| bad(&path, format!("metadata.json is not JSON: {e}")))?;
    let field = |k: &str| {
        meta.get(k)
            .ok_or_else(|| bad(&path, format!("metadata.json has no '{k}'")))
    };
    let dataset_id = field("dataset_id")?
        .as_str()
        .ok_or_else(|| bad(&path, "'dataset_id' is not a string"))?
        .to_string();
    if let Some(format) = meta.get("data_format").and_then(Value::as_str)
        && format != "hdf5"
    {
        return Err(bad(
            &path,
            format!("data_format '{format}' (pdt reads 'hdf5')"),
        ));
    }
    let spec: Value = field("env_spec")?
        .as_str()
        .and_then(|s| serde_json::from_str(s).ok())
        .ok_or_else(|| bad(&path, "'env_spec' is not a gymnasium EnvSpec in JSON"))?;
    let env_spec_id = spec
        .get("id")
        .and_then(Value::as_str)
        .ok_or_else(|| bad(&path, "'env_spec' has no id"))?
        .to_string();
    let env = env_of_spec(&env_spec_id).ok_or_else(|| {
        bad(
            &path,
            format!(
                "env_spec '{env_spec_id}' is not one pdt simulates (HalfCheetah, Hopper, Walker2d, \
                 FrankaKitchen)"
            ),
        )
    })?;
    for space in ["observation_space", "action_space"] {
        // Kitchen observes gymnasium-robotics' dict, read into D4RL's flat layout below.
        let dict_ok = env == EnvId::Kitchen && space == "observation_space";
        if let Some(s) = meta.get(space).and_then(Value::as_str)
            && let Ok(v) = serde_json::from_str::<Value>(s)
            && v.get("type").and_then(Value::as_str) != Some("Box")
            && !dict_ok
        {
            return Err(bad(
                &path,
                format!("{space} is not a Box (pdt reads flat arrays)"),
            ));
        }
    }
    let score = |k: &str| meta.get(k).and_then(Value::as_f64);
    Ok(MinariInfo {
        dataset_id,
        env_spec_id,
        env,
        ref_min_score: score("ref_min_score"),
        ref_max_score: score("ref_max_score"),
    })
}

/// Reads a Minari dataset (`path`: its directory or its `data/`) as a D4RL-layout file and what
/// its metadata says. The sha256 is of `metadata.json`'s bytes then `main_data.hdf5`'s.
pub fn read_minari(path: &Path) -> Result<(SourceFile, MinariInfo)> {
    let data = minari_data_dir(path)
        .ok_or_else(|| bad(path, "no data/metadata.json or data/main_data.hdf5"))?;
    let info = read_minari_info(&data)?;
    let file_path = data.join(DATA_FILE);
    let file = open_hdf5(&file_path)?;
    let meta_path = data.join(METADATA_FILE);
    let sha256 = sha256_files(&[&meta_path, &file_path])?;
    let size = |p: &Path| {
        std::fs::metadata(p)
            .map(|m| m.len())
            .map_err(|e| DataError::io(p, e))
    };
    let n_bytes = size(&meta_path)? + size(&file_path)?;
    let reader = Reader {
        path: &file_path,
        file: &file,
        file_bytes: n_bytes,
    };
    let mut steps = Steps::default();
    let mut next = Vec::new();
    let mut rewards = Vec::new();
    let groups = file.root().groups().map_err(|e| reader.err(e))?;
    let mut episodes: Vec<(u64, &String)> = groups
        .iter()
        .filter_map(|g| g.strip_prefix("episode_")?.parse().ok().map(|i| (i, g)))
        .collect();
    episodes.sort();
    if episodes.is_empty() {
        return Err(DataError::Empty { path: file_path });
    }
    for (_, name) in &episodes {
        let key = |k: &str| format!("{name}/{k}");
        let shape = reader.shape(&key("actions"))?;
        let t = *shape.first().unwrap_or(&0);
        let kitchen = info.env == EnvId::Kitchen;
        let obs_key = match kitchen {
            true => key("observations/observation"),
            false => key("observations"),
        };
        let obs_rows = reader.shape(&obs_key)?.first().copied().unwrap_or(0);
        if obs_rows != t + 1 {
            return Err(bad(
                &file_path,
                format!("{name}/observations has {obs_rows} rows, want actions' {t} + 1"),
            ));
        }
        if t == 0 {
            continue;
        }
        let obs = match kitchen {
            true => kitchen_obs(&reader, &file_path, name, t + 1)?,
            false => reader.matrix(&key("observations"), t + 1, true)?,
        };
        let act = reader.matrix(&key("actions"), t, true)?;
        if steps.obs_dim == 0 {
            (steps.obs_dim, steps.act_dim) = (obs.cols, act.cols);
        } else if (obs.cols, act.cols) != (steps.obs_dim, steps.act_dim) {
            return Err(bad(
                &file_path,
                format!(
                    "{name} has obs {} / act {}, the first episode {} / {}",
                    obs.cols, act.cols, steps.obs_dim, steps.act_dim
                ),
            ));
        }
        let o = obs.cols;
        steps
            .observations
            .extend_from_slice(&obs.data[..t as usize * o]);
        next.extend_from_slice(&obs.data[o..]);
        steps.actions.extend_from_slice(&act.data);
        rewards.extend(reader.matrix(&key("rewards"), t, false)?.data);
        let terms = reader.flags(&key("terminations"), t)?;
        let mut truncs = reader.flags(&key("truncations"), t)?;
        // An episode's last step ends it: a Minari episode that ends neither way (a recording
        // cut short) still ends a pdt trajectory there, as a time limit.
        if let (Some(last), Some(&term)) = (truncs.last_mut(), terms.last()) {
            *last |= !term;
        }
        steps.terminals.extend(terms);
        steps.timeouts.extend(truncs);
    }
    if steps.is_empty() {
        return Err(DataError::Empty { path: file_path });
    }
    steps.next_observations = Some(next);
    let mut minari = BTreeMap::new();
    let text = |v: &str| {
        MetaNode::Array(MetaArray {
            shape: Vec::new(),
            values: Values::Str(vec![v.to_string()]),
        })
    };
    minari.insert("dataset_id".to_string(), text(&info.dataset_id));
    minari.insert("env_spec_id".to_string(), text(&info.env_spec_id));
    for (k, v) in [
        ("ref_min_score", info.ref_min_score),
        ("ref_max_score", info.ref_max_score),
    ] {
        if let Some(v) = v {
            minari.insert(
                k.to_string(),
                MetaNode::Array(MetaArray {
                    shape: Vec::new(),
                    values: Values::F64(vec![v]),
                }),
            );
        }
    }
    let metadata = BTreeMap::from([("minari".to_string(), MetaNode::Group(minari))]);
    let source = SourceFile {
        data: D4rlFile {
            steps,
            rewards,
            metadata,
            ignored_keys: Vec::new(),
        },
        sha256,
        bytes: n_bytes,
    };
    Ok((source, info))
}

/// A Minari kitchen episode's dict observations (`observation` 59: robot qpos, robot qvel,
/// object qpos, object qvel; `desired_goal/<task>`) as D4RL's 60-dim rows: robot qpos, object
/// qpos, and each task's goal at its qpos indices (SPEC.md §11).
fn kitchen_obs(reader: &Reader, file_path: &Path, episode: &str, rows: u64) -> Result<Matrix> {
    let flat = reader.matrix(&format!("{episode}/observations/observation"), rows, true)?;
    if flat.cols != 59 {
        return Err(bad(
            file_path,
            format!(
                "{episode}/observations/observation has {} columns, kitchen's 59",
                flat.cols
            ),
        ));
    }
    let goals_at = format!("{episode}/observations/desired_goal");
    let group = reader.file.group(&goals_at).map_err(|e| reader.err(e))?;
    let mut goals = Vec::new();
    for task in group.datasets().map_err(|e| reader.err(e))? {
        let (idx, _) = crate::kitchen::task(&task)
            .ok_or_else(|| bad(file_path, format!("{goals_at}/{task}: not a kitchen task")))?;
        let m = reader.matrix(&format!("{goals_at}/{task}"), rows, true)?;
        if m.cols != idx.len() {
            return Err(bad(
                file_path,
                format!(
                    "{goals_at}/{task} has {} columns, the task {}",
                    m.cols,
                    idx.len()
                ),
            ));
        }
        goals.push((idx, m));
    }
    let mut data = Vec::with_capacity(rows as usize * 60);
    for r in 0..rows as usize {
        let row = &flat.data[r * 59..(r + 1) * 59];
        data.extend_from_slice(&row[..9]);
        data.extend_from_slice(&row[18..39]);
        let mut goal = [0.0f32; 30];
        for (idx, m) in &goals {
            for (k, &j) in idx.iter().enumerate() {
                goal[j] = m.data[r * m.cols + k];
            }
        }
        data.extend_from_slice(&goal);
    }
    Ok(Matrix { data, cols: 60 })
}

/// gymnasium's EnvSpec of a pdt env, as `EnvSpec.to_json()` writes it (gymnasium 1.x); `dir`,
/// the dataset being written, names it in the error.
fn env_spec_json(env: EnvId, version: u32, dir: &Path) -> Result<String> {
    let (class, module) = match env {
        EnvId::Halfcheetah => ("HalfCheetah", "half_cheetah"),
        EnvId::Hopper => ("Hopper", "hopper"),
        EnvId::Walker2d => ("Walker2d", "walker2d"),
        other => {
            return Err(unwritable(
                dir,
                format!("{} has no gymnasium env Minari knows", other.name()),
            ));
        }
    };
    let threshold = match env {
        EnvId::Halfcheetah => json!(4800.0),
        EnvId::Hopper => json!(3800.0),
        _ => Value::Null,
    };
    let spec = json!({
        "id": format!("{class}-v{version}"),
        "entry_point": format!("gymnasium.envs.mujoco.{module}_v{version}:{class}Env"),
        "reward_threshold": threshold,
        "nondeterministic": false,
        "max_episode_steps": 1000,
        "order_enforce": true,
        "disable_env_checker": false,
        "kwargs": {},
        "additional_wrappers": [],
        "vector_entry_point": Value::Null,
    });
    Ok(spec.to_string())
}

/// A `Box` space in Minari's serialization.
fn box_space(dtype: &str, dim: usize, bound: Option<f64>) -> String {
    let (low, high): (Value, Value) = match bound {
        Some(b) => (json!(vec![-b; dim]), json!(vec![b; dim])),
        // JSON has no infinities; Minari (Python's json) writes them as bare -Infinity.
        None => (json!("-inf"), json!("inf")),
    };
    let mut text = json!({"type": "Box", "dtype": dtype, "shape": [dim], "low": low, "high": high})
        .to_string();
    if bound.is_none() {
        let inf = |s: &str| format!("[{}]", vec![s; dim].join(", "));
        text = text
            .replace("\"-inf\"", &inf("-Infinity"))
            .replace("\"inf\"", &inf("Infinity"));
    }
    text
}

/// Writes `data` (a pdt dataset as the D4RL layout, with `next_observations`) as the Minari
/// dataset `dataset_id` under `root` (`root/<dataset_id>/data/`), for gymnasium's `-v{version}`
/// env. The files go to temporary names first, and the dataset's directory is renamed into
/// place once complete.
pub fn write_minari(
    root: &Path,
    dataset_id: &str,
    env: EnvId,
    version: u32,
    data: &D4rlFile,
    reference: (f64, f64),
) -> Result<PathBuf> {
    let dir = root.join(dataset_id);
    if dataset_id.split('/').any(|p| p.is_empty() || p == "..") || !dataset_id.contains("-v") {
        return Err(unwritable(
            &dir,
            format!("dataset id '{dataset_id}' is not of the form namespace/name-vN"),
        ));
    }
    let s = &data.steps;
    let next = s.next_observations.as_ref().ok_or_else(|| {
        unwritable(
            &dir,
            "the dataset has no next_observations: an episode's last state is unknown",
        )
    })?;
    env_spec_json(env, version, &dir)?;
    let staging = dir.with_file_name(format!(
        ".{}.tmp-{}",
        dir.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        std::process::id()
    ));
    let written = write_files(&staging, dataset_id, env, version, data, next, reference);
    if let Err(e) = written {
        let _ = std::fs::remove_dir_all(&staging);
        return Err(e);
    }
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(|e| DataError::io(&dir, e))?;
    }
    crate::durable::place(&staging, &dir)?;
    Ok(dir)
}

/// The dataset's two files under `staging/data/`.
fn write_files(
    staging: &Path,
    dataset_id: &str,
    env: EnvId,
    version: u32,
    data: &D4rlFile,
    next: &[f32],
    reference: (f64, f64),
) -> Result<()> {
    let s = &data.steps;
    let data_dir = staging.join("data");
    let spec = env_spec_json(env, version, &data_dir)?;
    let (o, a) = (s.obs_dim, s.act_dim);
    let spans = crate::split_trajectories(&s.terminals, &s.timeouts);
    std::fs::create_dir_all(&data_dir).map_err(|e| DataError::io(&data_dir, e))?;
    let file_path = data_dir.join(DATA_FILE);
    let bool_type = bool_enum_type(&file_path)?;
    let mut fb = h5::FileBuilder::new();
    for (i, span) in spans.iter().enumerate() {
        let (start, end) = (span.start, span.start + span.len);
        let t = (end - start) as u64;
        let mut g = fb.create_group(&format!("episode_{i}"));
        g.set_attr("id", h5::AttrValue::I64(i as i64));
        g.set_attr("total_steps", h5::AttrValue::I64(t as i64));
        let mut obs: Vec<f64> = s.observations[start * o..end * o]
            .iter()
            .map(|&x| f64::from(x))
            .collect();
        obs.extend(next[(end - 1) * o..end * o].iter().map(|&x| f64::from(x)));
        g.create_dataset("observations")
            .with_f64_data(&obs)
            .with_shape(&[t + 1, o as u64]);
        g.create_dataset("actions")
            .with_f32_data(&s.actions[start * a..end * a])
            .with_shape(&[t, a as u64]);
        let rewards: Vec<f64> = data.rewards[start..end]
            .iter()
            .map(|&r| f64::from(r))
            .collect();
        g.create_dataset("rewards")
            .with_f64_data(&rewards)
            .with_shape(&[t]);
        for (name, flags) in [("terminations", &s.terminals), ("truncations", &s.timeouts)] {
            let bytes: Vec<u8> = flags[start..end].iter().map(|&b| u8::from(b)).collect();
            g.create_dataset(name)
                .with_enum_u8_data(bool_type.clone(), &bytes)
                .with_shape(&[t]);
        }
        let infos = g.create_group("infos");
        g.add_group(infos.finish());
        fb.add_group(g.finish());
    }
    fb.write(&file_path)
        .map_err(|e| write_err(&file_path, e.to_string()))?;
    let meta = json!({
        "total_episodes": spans.len(),
        "total_steps": s.len(),
        "data_format": "hdf5",
        "jpeg_encoding": true,
        "observation_space": box_space("float64", o, None),
        "action_space": box_space("float32", a, Some(1.0)),
        "env_spec": spec,
        "dataset_id": dataset_id,
        "algorithm_name": "pdt",
        "author": ["pdt"],
        "author_email": ["pdt@localhost"],
        "code_permalink": "https://github.com/pdt",
        "description": format!("Exported by pdt {}", env!("CARGO_PKG_VERSION")),
        "minari_version": "0.5.4",
        "ref_min_score": reference.0,
        "ref_max_score": reference.1,
        "num_episodes_average_score": 100,
        "dataset_size": 0.0,
    });
    let meta_path = data_dir.join(METADATA_FILE);
    std::fs::write(&meta_path, meta.to_string()).map_err(|e| DataError::io(&meta_path, e))
}
