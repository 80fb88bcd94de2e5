//! The environments pdt knows: names, D4RL reference scores, and guessing the env from a
//! D4RL file name. This is the one place the reference-score table lives (SPEC.md §2).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// An environment family a dataset belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EnvId {
    Halfcheetah,
    Hopper,
    Walker2d,
    Maze2dUmaze,
    Maze2dMedium,
    Maze2dLarge,
    Kitchen,
}

/// D4RL's reference returns, used for the normalized score
/// `100 * (R - min) / (max - min)`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReferenceScores {
    pub min: f64,
    pub max: f64,
}

impl ReferenceScores {
    /// D4RL-normalized score of a raw return.
    pub fn normalize(&self, ret: f64) -> f64 {
        100.0 * (ret - self.min) / (self.max - self.min)
    }
}

impl EnvId {
    /// Every known env, in the order `--help` lists them.
    pub const ALL: [EnvId; 7] = [
        EnvId::Halfcheetah,
        EnvId::Hopper,
        EnvId::Walker2d,
        EnvId::Maze2dUmaze,
        EnvId::Maze2dMedium,
        EnvId::Maze2dLarge,
        EnvId::Kitchen,
    ];

    /// The name used on the command line and in manifests.
    pub fn name(self) -> &'static str {
        match self {
            EnvId::Halfcheetah => "halfcheetah",
            EnvId::Hopper => "hopper",
            EnvId::Walker2d => "walker2d",
            EnvId::Maze2dUmaze => "maze2d-umaze",
            EnvId::Maze2dMedium => "maze2d-medium",
            EnvId::Maze2dLarge => "maze2d-large",
            EnvId::Kitchen => "kitchen",
        }
    }

    /// D4RL's reference scores (the `-v1` maze2d and `-v0` kitchen tables).
    pub fn reference(self) -> ReferenceScores {
        let (min, max) = match self {
            EnvId::Halfcheetah => (-280.178953, 12135.0),
            EnvId::Hopper => (-20.272305, 3234.3),
            EnvId::Walker2d => (1.629008, 4592.3),
            EnvId::Maze2dUmaze => (23.85, 161.86),
            EnvId::Maze2dMedium => (13.13, 277.39),
            EnvId::Maze2dLarge => (6.7, 273.99),
            EnvId::Kitchen => (0.0, 4.0),
        };
        ReferenceScores { min, max }
    }

    /// The fixed target return the Decision Transformer paper evaluates this env with (Chen et
    /// al. 2021, its D4RL runs and its reference code); `None` where it gives none (maze2d,
    /// kitchen).
    pub fn chen_target(self) -> Option<f64> {
        match self {
            EnvId::Halfcheetah => Some(6000.0),
            EnvId::Hopper => Some(3600.0),
            EnvId::Walker2d => Some(5000.0),
            _ => None,
        }
    }

    /// Returns-to-go are divided by this before they enter the model (SPEC.md §1).
    pub fn rtg_scale(self) -> f32 {
        match self {
            EnvId::Halfcheetah | EnvId::Hopper | EnvId::Walker2d => 1000.0,
            _ => 1.0,
        }
    }

    /// Steps after which an episode is truncated (gymnasium's and D4RL's limits).
    pub fn max_episode_steps(self) -> usize {
        match self {
            EnvId::Halfcheetah | EnvId::Hopper | EnvId::Walker2d => 1000,
            EnvId::Maze2dUmaze => 300,
            EnvId::Maze2dMedium => 600,
            EnvId::Maze2dLarge => 800,
            EnvId::Kitchen => 280,
        }
    }

    /// Guess the env from a D4RL-style file name (`hopper-medium-replay-v2.hdf5`,
    /// `maze2d-umaze-v1.hdf5`, `kitchen_partial.hdf5`, `halfcheetah_medium-v2.hdf5`).
    pub fn guess_from_file_name(name: &str) -> Option<EnvId> {
        let lower = name.to_ascii_lowercase().replace('_', "-");
        // Longest names first, so `maze2d-umaze` wins over a bare `maze2d`.
        let candidates = [
            ("maze2d-umaze", EnvId::Maze2dUmaze),
            ("maze2d-medium", EnvId::Maze2dMedium),
            ("maze2d-large", EnvId::Maze2dLarge),
            ("halfcheetah", EnvId::Halfcheetah),
            ("half-cheetah", EnvId::Halfcheetah),
            ("walker2d", EnvId::Walker2d),
            ("walker", EnvId::Walker2d),
            ("hopper", EnvId::Hopper),
            ("kitchen", EnvId::Kitchen),
        ];
        // antmaze files contain "maze" but are not maze2d; none of the names above match them.
        candidates
            .iter()
            .find(|(needle, _)| lower.contains(needle))
            .map(|&(_, env)| env)
    }
}

impl fmt::Display for EnvId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The error of parsing an unknown env name; lists the known ones.
#[derive(Debug, thiserror::Error)]
#[error("unknown env '{0}' (known: {known})", known = known_names())]
pub struct UnknownEnv(pub String);

fn known_names() -> String {
    EnvId::ALL
        .iter()
        .map(|e| e.name())
        .collect::<Vec<_>>()
        .join(", ")
}

impl FromStr for EnvId {
    type Err = UnknownEnv;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        EnvId::ALL
            .iter()
            .copied()
            .find(|e| e.name() == s)
            .ok_or_else(|| UnknownEnv(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn guesses_env_from_d4rl_file_names() {
        let cases = [
            ("hopper-medium-replay-v2.hdf5", Some(EnvId::Hopper)),
            (
                "halfcheetah_medium_expert-v2.hdf5",
                Some(EnvId::Halfcheetah),
            ),
            ("walker2d-expert-v2.hdf5", Some(EnvId::Walker2d)),
            ("maze2d-umaze-sparse-v1.hdf5", Some(EnvId::Maze2dUmaze)),
            ("maze2d-large-dense-v1.hdf5", Some(EnvId::Maze2dLarge)),
            (
                "mini_kitchen_microwave_kettle_light_slider-v0.hdf5",
                Some(EnvId::Kitchen),
            ),
            ("antmaze-umaze-v0.hdf5", None),
            ("data.hdf5", None),
        ];
        for (name, want) in cases {
            assert_eq!(EnvId::guess_from_file_name(name), want, "{name}");
        }
    }

    #[test]
    fn names_round_trip_and_unknown_names_list_the_known_ones() {
        for env in EnvId::ALL {
            assert_eq!(env.name().parse::<EnvId>().unwrap(), env);
        }
        let err = "ant".parse::<EnvId>().unwrap_err().to_string();
        assert!(err.contains("hopper") && err.contains("'ant'"), "{err}");
    }

    #[test]
    fn normalized_score_matches_d4rl_formula() {
        let r = EnvId::Hopper.reference();
        assert!((r.normalize(3234.3) - 100.0).abs() < 1e-9);
        assert!(r.normalize(-20.272305).abs() < 1e-9);
    }
}
