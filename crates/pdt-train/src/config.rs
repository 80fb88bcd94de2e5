//! The training config: one struct with grouped sections (CORL-style), every field settable from
//! a TOML file and overridable by a flag. Defaults are SPEC.md §1's (the DT paper's, which kzl
//! and CORL agree on). The effective config is saved in the run directory and the checkpoint.

use std::path::Path;
use std::str::FromStr;

use pdt_data::Subset;
pub use pdt_model::ModelSection;
use pdt_model::{DtTarget, PolicyConfig};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::{BadSteps, Result, TrainError};

/// Everything a run depends on besides the data.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub model: ModelSection,
    pub train: TrainSection,
    pub finetune: FinetuneSection,
}

/// The optimisation loop.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainSection {
    pub steps: u64,
    pub batch_size: usize,
    /// AdamW learning rate after warm-up.
    pub lr: f64,
    pub weight_decay: f64,
    /// Linear warm-up from 0 to `lr` over this many steps.
    pub warmup_steps: u64,
    /// Clip the global gradient norm to this.
    pub grad_clip: f64,
    pub seed: u64,
    /// Compute threads; 0 = every core. Part of the config because results depend on it.
    pub threads: usize,
    /// Pre-training only: mask RTG keys in attention (the paper's default; Table 2 ablates it).
    pub rtg_mask: bool,
    /// Write `metrics.jsonl` every this many steps.
    pub log_every: u64,
    /// Write the checkpoint every this many steps (and at the end).
    pub save_every: u64,
}

/// Fine-tuning on labelled trajectories.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FinetuneSection {
    /// Labelled trajectories: a number or `all`.
    pub trajectories: Subset,
    /// Seed of the labelled subset's sample (separate from the training seed).
    pub subset_seed: u64,
    pub freeze: Freeze,
    /// Train the RTG head (loss = action MSE + `rtg_weight` x cross-entropy); false is the
    /// maze2d table's "w/o RTG prediction" ablation.
    pub rtg_head: bool,
    pub rtg_weight: f64,
    /// How the RTG loss's gradient reaches the weights (docs/SCIENCE.md has the study).
    pub rtg_gradient: RtgGradient,
    /// The fixed target a DT-mode evaluation of the run aims at when none is asked for (the DT
    /// baseline, the `rtg_head = false` ablation): `"labelled-best"` (the labelled subset's
    /// best return, the default), `"chen"` (Chen et al.'s per-env target) or a return.
    pub dt_target: DtTarget,
}

/// How fine-tuning combines the action loss's gradient `g_a` with the RTG loss's `g_r`
/// (`w` = `rtg_weight`, `c` = `grad_clip`). The cross-entropy's gradient is tens of
/// times the action MSE's; in one jointly clipped sum it steers the shared trunk alone and the
/// action loss rises (docs/SCIENCE.md).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RtgGradient {
    /// Paper Eq. 2 as written: `clip(g_a + w g_r, c)`, one backward pass.
    Joint,
    /// `clip(g_a, c) + w clip(g_r, c)`: each loss clipped on its own (two backward passes).
    ClipEach,
    /// `clip(g_a + w |g_a|/|g_r| g_r, c)`: the RTG gradient rescaled to the action gradient's
    /// norm, so `w` is the ratio of the two (two backward passes).
    Normalized,
    /// The RTG head reads the trunk through a stop-gradient: the trunk and action head get
    /// `clip(g_a, c)`, the RTG head `clip(w g_r, c)` (one backward pass). The action path
    /// trains exactly as with `rtg_head = false`.
    Detached,
}

impl FromStr for RtgGradient {
    type Err = pdt_model::NameError;

    fn from_str(s: &str) -> std::result::Result<Self, pdt_model::NameError> {
        pdt_model::parse_name("rtg gradient", s)
    }
}

/// Which parameters fine-tuning leaves alone (paper Figure 4).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Freeze {
    None,
    Attention,
    AttentionMlp,
}

impl FromStr for Freeze {
    type Err = pdt_model::NameError;

    fn from_str(s: &str) -> std::result::Result<Self, pdt_model::NameError> {
        pdt_model::parse_name("freeze", s)
    }
}

impl Default for TrainSection {
    fn default() -> Self {
        TrainSection {
            steps: 100_000,
            batch_size: 64,
            lr: 1e-4,
            weight_decay: 1e-4,
            warmup_steps: 10_000,
            grad_clip: 0.25,
            seed: 0,
            threads: 0,
            rtg_mask: true,
            log_every: 100,
            save_every: 5_000,
        }
    }
}

impl Default for FinetuneSection {
    fn default() -> Self {
        FinetuneSection {
            trajectories: Subset::Count(10),
            subset_seed: 0,
            freeze: Freeze::None,
            rtg_head: true,
            rtg_weight: 1.0,
            // docs/SCIENCE.md: chosen by its rule before the grid was symmetric; with it, `Joint`
            // at weight 0.001 leads on the tuning data and trails on the confirmation data (a tie),
            // so this stays until the longer presets, which run `pdt-joint` beside it, decide.
            rtg_gradient: RtgGradient::Detached,
            dt_target: DtTarget::LabelledBest,
        }
    }
}

impl PolicyConfig for TrainConfig {
    fn model(&self) -> &ModelSection {
        &self.model
    }

    fn rtg_mask(&self) -> bool {
        self.train.rtg_mask
    }

    fn rtg_head(&self) -> bool {
        self.finetune.rtg_head
    }

    fn dt_target(&self) -> DtTarget {
        self.finetune.dt_target
    }
}

impl TrainConfig {
    /// Reads a TOML file; missing fields keep their defaults, unknown ones are errors.
    pub fn from_toml_file(path: &Path) -> Result<Self> {
        read_toml(path)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }

    /// Sets one field by name, `n_layer` or `model.n_layer` (field names are unique across the
    /// sections), from a JSON value; Python's keyword arguments arrive this way. Step counts
    /// also take strings (`"100k"`).
    pub fn set(&mut self, key: &str, value: serde_json::Value) -> Result<()> {
        set_field(self, key, value)
    }

    /// Refuses settings no run can use, with the field's name.
    pub fn validate(&self) -> Result<()> {
        let m = &self.model;
        let t = &self.train;
        let bad = |field: &str, why: &str| {
            Err(TrainError::BadSetting {
                field: field.into(),
                why: why.into(),
            })
        };
        if m.context == 0 {
            return bad("model.context", "must be at least 1");
        }
        if m.n_head == 0 || !m.embed_dim.is_multiple_of(m.n_head) {
            return bad("model.n_head", "must divide model.embed_dim");
        }
        if m.n_layer == 0 {
            return bad("model.n_layer", "must be at least 1");
        }
        if !(0.0..1.0).contains(&m.dropout) {
            return bad("model.dropout", "must be in [0, 1)");
        }
        if m.rtg_bins < 2 {
            return bad("model.rtg_bins", "must be at least 2");
        }
        if t.batch_size == 0 {
            return bad("train.batch_size", "must be at least 1");
        }
        if !(t.lr > 0.0 && t.lr.is_finite()) {
            return bad("train.lr", "must be a positive number");
        }
        if t.grad_clip.is_nan() || t.grad_clip <= 0.0 {
            return bad("train.grad_clip", "must be positive");
        }
        let w = self.finetune.rtg_weight;
        if !(w >= 0.0 && w.is_finite()) {
            return bad("finetune.rtg_weight", "must be a non-negative number");
        }
        if t.log_every == 0 || t.save_every == 0 {
            return bad("train.log_every / train.save_every", "must be at least 1");
        }
        Ok(())
    }
}

/// A config read from a TOML file; an unknown field or a bad value names the file.
pub fn read_toml<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    parse_toml(&text, path)
}

fn parse_toml<T: DeserializeOwned>(text: &str, path: &Path) -> Result<T> {
    toml::from_str(text).map_err(|e| TrainError::Config {
        path: path.to_path_buf(),
        detail: e.message().to_string(),
    })
}

/// Sets the fields a TOML config file sets onto `base` and leaves the others as `base` has
/// them (a fine-tuning's base holds the pre-trained model). The file is read as a whole config
/// first, so an unknown field or a bad value names the file.
pub fn overlay_toml<T: Serialize + DeserializeOwned>(base: &mut T, path: &Path) -> Result<()> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::io(path, e))?;
    let written: toml::Table = parse_toml(&text, path)?;
    overlay(base, &written).map_err(|e| match e {
        TrainError::BadSetting { field, why } => TrainError::Config {
            path: path.to_path_buf(),
            detail: format!("{field}: {why}"),
        },
        e => e,
    })
}

/// [`overlay_toml`] of a document already read (an experiment file's sections).
pub fn overlay<T: Serialize + DeserializeOwned>(base: &mut T, doc: &toml::Table) -> Result<()> {
    let sections = doc.keys().cloned().collect::<Vec<_>>().join("], [");
    let bad = |why: String| TrainError::BadSetting {
        field: format!("[{sections}]"),
        why,
    };
    let parsed: T = toml::Value::Table(doc.clone())
        .try_into()
        .map_err(|e: toml::de::Error| bad(e.message().to_string()))?;
    let parsed = serde_json::to_value(&parsed).map_err(|e| bad(e.to_string()))?;
    let mut tree = serde_json::to_value(&*base).map_err(|e| bad(e.to_string()))?;
    for (section, table) in doc {
        for key in table.as_table().into_iter().flat_map(|t| t.keys()) {
            if let (Some(slot), Some(value)) = (
                tree.get_mut(section).and_then(|s| s.get_mut(key)),
                parsed.get(section).and_then(|s| s.get(key)),
            ) {
                *slot = value.clone();
            }
        }
    }
    *base = serde_json::from_value(tree).map_err(|e| bad(e.to_string()))?;
    Ok(())
}

/// Sets one field of a config of TOML-style sections by name, `field` or `section.field` (a
/// bare name must be unique across the sections), from a JSON value. Step counts also take
/// strings (`"100k"`).
pub fn set_field<T: Serialize + DeserializeOwned>(
    cfg: &mut T,
    key: &str,
    value: serde_json::Value,
) -> Result<()> {
    let bad = |why: String| TrainError::BadSetting {
        field: key.into(),
        why,
    };
    let mut tree = serde_json::to_value(&*cfg).map_err(|e| bad(e.to_string()))?;
    let (section, field) = match key.split_once('.') {
        Some((section, field)) => (section.to_string(), field),
        None => {
            let owner = tree
                .as_object()
                .into_iter()
                .flatten()
                .find(|(_, s)| s.get(key).is_some())
                .map(|(name, _)| name.clone());
            match owner {
                Some(s) => (s, key),
                None => return Err(bad(format!("no such setting (known: {})", known(&tree)))),
            }
        }
    };
    let value = match (field, value) {
        ("steps" | "warmup_steps" | "log_every" | "save_every", serde_json::Value::String(v)) => {
            parse_steps(&v).map_err(|e| bad(e.to_string()))?.into()
        }
        (_, v) => v,
    };
    match tree.get_mut(&section).and_then(|s| s.get_mut(field)) {
        Some(slot) => *slot = value,
        None => return Err(bad(format!("no such setting (known: {})", known(&tree)))),
    }
    *cfg = serde_json::from_value(tree).map_err(|e| bad(e.to_string()))?;
    Ok(())
}

fn known(tree: &serde_json::Value) -> String {
    let mut names: Vec<&str> = tree
        .as_object()
        .into_iter()
        .flat_map(|o| o.values())
        .filter_map(|s| s.as_object())
        .flat_map(|s| s.keys().map(String::as_str))
        .collect();
    names.sort_unstable();
    names.join(", ")
}

/// The thread count a `threads` setting means: `0` is every core.
pub fn thread_count(threads: usize) -> usize {
    match threads {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        n => n,
    }
}

/// Parses step counts the way people write them: `100k`, `1m`, `2500`, `1_000`.
pub fn parse_steps(s: &str) -> std::result::Result<u64, BadSteps> {
    let t = s.trim().to_ascii_lowercase().replace('_', "");
    let (num, mult) = match t.strip_suffix('k') {
        Some(n) => (n, 1_000f64),
        None => match t.strip_suffix('m') {
            Some(n) => (n, 1_000_000f64),
            None => (t.as_str(), 1f64),
        },
    };
    match num.parse::<f64>() {
        Ok(v) if v >= 0.0 && v.is_finite() && (v * mult).fract() == 0.0 => Ok((v * mult) as u64),
        _ => Err(BadSteps(s.to_string())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steps_accept_suffixes() {
        assert_eq!(parse_steps("100k"), Ok(100_000));
        assert_eq!(parse_steps("1m"), Ok(1_000_000));
        assert_eq!(parse_steps("1.5k"), Ok(1_500));
        assert_eq!(parse_steps("2_500"), Ok(2_500));
        assert!(parse_steps("ten").is_err());
        assert!(parse_steps("1.0001k").is_err());
        assert_eq!(
            parse_steps("ten").unwrap_err().to_string(),
            "'ten' is not a step count (e.g. 2500, 100k, 1m)"
        );
    }

    #[test]
    fn the_fine_tuning_enums_name_what_they_take() {
        assert_eq!("clip-each".parse(), Ok(RtgGradient::ClipEach));
        assert_eq!("attention-mlp".parse(), Ok(Freeze::AttentionMlp));
        assert_eq!(
            "x".parse::<RtgGradient>().unwrap_err().to_string(),
            "unknown rtg gradient 'x' (joint, clip-each, normalized, detached)"
        );
        assert_eq!(
            "x".parse::<Freeze>().unwrap_err().to_string(),
            "unknown freeze 'x' (none, attention, attention-mlp)"
        );
    }

    #[test]
    fn toml_sets_fields_and_keeps_defaults() {
        let cfg: TrainConfig =
            toml::from_str("[model]\nn_layer = 2\n[train]\nlr = 3e-4\n").unwrap();
        assert_eq!(cfg.model.n_layer, 2);
        assert_eq!(cfg.train.lr, 3e-4);
        assert_eq!(cfg.train.batch_size, 64);
        let back: TrainConfig = toml::from_str(&cfg.to_toml()).unwrap();
        assert_eq!(back, cfg);
        assert!(toml::from_str::<TrainConfig>("[model]\nlayers = 2\n").is_err());
        // A count is a number or its text; `all` is a word.
        for (text, want) in [
            ("25", Subset::Count(25)),
            ("\"25\"", Subset::Count(25)),
            ("\"all\"", Subset::All),
        ] {
            let c: TrainConfig =
                toml::from_str(&format!("[finetune]\ntrajectories = {text}\n")).unwrap();
            assert_eq!(c.finetune.trajectories, want);
        }
        for bad in ["0", "\"some\"", "-3"] {
            assert!(
                toml::from_str::<TrainConfig>(&format!("[finetune]\ntrajectories = {bad}\n"))
                    .is_err(),
                "{bad}"
            );
        }
    }

    #[test]
    fn set_finds_the_section_and_checks_the_type() {
        let mut c = TrainConfig::default();
        c.set("n_layer", 2.into()).unwrap();
        c.set("train.lr", 3e-4.into()).unwrap();
        c.set("steps", "2.5k".into()).unwrap();
        c.set("trajectories", 25.into()).unwrap();
        c.set("freeze", "attention-mlp".into()).unwrap();
        c.set("token_order", "state-first".into()).unwrap();
        c.set("qkv_init", "xavier".into()).unwrap();
        assert_eq!(c.model.token_order, Some(pdt_model::TokenOrder::StateFirst));
        assert_eq!(c.model.qkv_init, pdt_model::QkvInit::Xavier);
        assert!(c.to_toml().contains("token_order = \"state-first\""));
        assert!(c.set("token_order", "sideways".into()).is_err());
        // Unset, the order is left out of the TOML rather than breaking it.
        let text = TrainConfig::default().to_toml();
        assert!(
            text.contains("n_layer") && !text.contains("token_order"),
            "{text}"
        );
        assert_eq!(
            toml::from_str::<TrainConfig>(&text).ok(),
            Some(TrainConfig::default())
        );
        assert_eq!(c.model.n_layer, 2);
        assert_eq!(c.train.lr, 3e-4);
        assert_eq!(c.train.steps, 2500);
        assert_eq!(c.finetune.trajectories, Subset::Count(25));
        c.set("trajectories", "all".into()).unwrap();
        assert_eq!(c.finetune.trajectories, Subset::All);
        assert!(c.set("trajectories", 0.into()).is_err());
        assert_eq!(c.finetune.freeze, Freeze::AttentionMlp);
        let unknown = c.set("layers", 2.into()).unwrap_err().to_string();
        assert!(
            unknown.contains("layers") && unknown.contains("n_layer"),
            "{unknown}"
        );
        let wrong = c.set("batch_size", "many".into()).unwrap_err().to_string();
        assert!(wrong.contains("batch_size"), "{wrong}");
        assert_eq!(c.train.batch_size, 64, "a refused value changes nothing");
    }

    #[test]
    fn defaults_are_the_spec() {
        let c = TrainConfig::default();
        assert_eq!(
            (
                c.model.embed_dim,
                c.model.n_layer,
                c.model.n_head,
                c.model.context
            ),
            (128, 3, 1, 20)
        );
        assert_eq!(
            (c.train.lr, c.train.weight_decay, c.train.warmup_steps),
            (1e-4, 1e-4, 10_000)
        );
        assert_eq!(
            (c.train.grad_clip, c.train.batch_size, c.model.rtg_bins),
            (0.25, 64, 64)
        );
        // docs/SCIENCE.md's study chose these (the paper's Eq. 2 as written is `joint`).
        assert_eq!(
            (c.finetune.rtg_weight, c.finetune.rtg_gradient),
            (1.0, RtgGradient::Detached)
        );
        c.validate().unwrap();
    }
}
