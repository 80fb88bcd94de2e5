//! Whether a run had stopped improving (docs/BUDGET.md): the plateau rule, fixed before the
//! budget study's runs, applied to each job's evaluation by epoch.
//!
//! With `w(e)` the mean of the D4RL-normalized scores of epochs `e-4..=e` (a five-epoch
//! window, the protocol's score at `e`), a run of E >= 10 epochs is
//! - **flat** when its last window `w(E)` is within [`TOLERANCE`] of its best window and not
//!   above the window before it, `w(E-5)`, by more than [`TOLERANCE`];
//! - **still rising** when `w(E) - w(E-5)` exceeds [`TOLERANCE`]: more epochs would score more;
//! - **past its peak** when it is not rising but its best window beats `w(E)` by more than
//!   [`TOLERANCE`] (the protocol reports `w(E)` regardless);
//! - **too short** under 10 epochs.
//!
//! A flat run's plateau starts at the first epoch whose window is within [`TOLERANCE`] of the
//! last: the budget the method needed.

use std::fmt::Write as _;

use serde::Serialize;

use crate::figure::Curves;

/// D4RL points.
pub const TOLERANCE: f64 = 1.0;

/// Epochs per window.
pub const WINDOW: usize = 5;

#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Verdict {
    Flat,
    StillRising,
    PastItsPeak,
    TooShort,
}

impl Verdict {
    pub fn name(self) -> &'static str {
        match self {
            Verdict::Flat => "flat",
            Verdict::StillRising => "still rising",
            Verdict::PastItsPeak => "past its peak",
            Verdict::TooShort => "too short",
        }
    }
}

/// One run's evaluation curve judged by the rule.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Plateau {
    pub epochs: usize,
    pub verdict: Verdict,
    /// `w(E)`, the protocol's score.
    pub last: f64,
    /// The best window and the epoch it ends at.
    pub best: f64,
    pub best_epoch: usize,
    /// `w(E) - w(E-5)`.
    pub rise: f64,
    /// Flat runs: the first epoch whose window is within the tolerance of the last.
    pub reached_at: Option<usize>,
}

impl Plateau {
    /// `scores[i]` is epoch `i + 1`'s score. `None` without a full window.
    pub fn of(scores: &[f64]) -> Option<Plateau> {
        let n = scores.len();
        if n < WINDOW {
            return None;
        }
        // windows[i] ends at epoch i + WINDOW.
        let windows: Vec<f64> = scores
            .windows(WINDOW)
            .map(|w| w.iter().sum::<f64>() / WINDOW as f64)
            .collect();
        let last = windows[windows.len() - 1];
        let (best_i, best) =
            windows
                .iter()
                .copied()
                .enumerate()
                .fold(
                    (0, f64::NEG_INFINITY),
                    |a, (i, w)| if w > a.1 { (i, w) } else { a },
                );
        let rise = match windows.len() > WINDOW {
            true => last - windows[windows.len() - 1 - WINDOW],
            false => f64::NAN,
        };
        let verdict = if n < 2 * WINDOW {
            Verdict::TooShort
        } else if rise > TOLERANCE {
            Verdict::StillRising
        } else if best - last > TOLERANCE {
            Verdict::PastItsPeak
        } else {
            Verdict::Flat
        };
        let reached_at = (verdict == Verdict::Flat)
            .then(|| windows.iter().position(|&w| w >= last - TOLERANCE))
            .flatten()
            .map(|i| i + WINDOW);
        Some(Plateau {
            epochs: n,
            verdict,
            last,
            best,
            best_epoch: best_i + WINDOW,
            rise,
            reached_at,
        })
    }

    /// From a job's curves (epochs in order, as the run logged them; a resumed run may log an
    /// epoch twice, and the later line wins).
    pub fn of_curves(c: &Curves) -> Option<Plateau> {
        let mut by_epoch: std::collections::BTreeMap<u64, f64> = Default::default();
        for &(e, s) in &c.eval {
            by_epoch.insert(e as u64, s);
        }
        let scores: Vec<f64> = by_epoch.into_values().collect();
        Plateau::of(&scores)
    }
}

/// One row of `plateau.md`.
pub struct Row {
    pub job: String,
    pub steps_per_epoch: Option<u64>,
    pub plateau: Option<Plateau>,
}

/// `plateau.md`: the rule's verdict on every job with an evaluation curve.
pub fn markdown(title: &str, rows: &[Row]) -> String {
    let mut s = format!(
        "# {title}: plateaus\n\nThe rule (docs/BUDGET.md): five-epoch windows of the D4RL-normalized \
         score; flat when the last is within {TOLERANCE} of the best and at most {TOLERANCE} above \
         the window five epochs earlier. `reached` is the first epoch within {TOLERANCE} of the \
         last window (steps: x steps per epoch).\n\n\
         | job | epochs | verdict | last 5 | best 5 (ends at) | rise over 5 | reached at (steps) |\n\
         |---|---:|---|---:|---:|---:|---:|\n"
    );
    for r in rows {
        let Some(p) = &r.plateau else {
            let _ = writeln!(s, "| {} | | no full window | | | | |", r.job);
            continue;
        };
        let reached = match (p.reached_at, r.steps_per_epoch) {
            (Some(e), Some(spe)) => format!("{e} ({})", e as u64 * spe),
            (Some(e), None) => e.to_string(),
            (None, _) => "-".into(),
        };
        let rise = match p.rise.is_nan() {
            true => "-".into(),
            false => format!("{:+.1}", p.rise),
        };
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.1} | {:.1} ({}) | {} | {} |",
            r.job,
            p.epochs,
            p.verdict.name(),
            p.last,
            p.best,
            p.best_epoch,
            rise,
            reached
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_rule_tells_flat_rising_peaked_and_short_runs_apart() {
        // Rises for ten epochs, then holds at 50 with noise of +-0.5.
        let flat: Vec<f64> = (1..=30)
            .map(|e| match e {
                e if e <= 10 => 5.0 * e as f64,
                e => 50.0 + if e % 2 == 0 { 0.5 } else { -0.5 },
            })
            .collect();
        let p = Plateau::of(&flat).unwrap();
        assert_eq!(p.verdict, Verdict::Flat);
        assert!((p.last - 50.1).abs() < 1e-9);
        // Within 1 point of the last window (50.1): not the one ending at epoch 13 (45, 50,
        // 49.5, 50.5, 49.5 -> 48.9), the one ending at 14 (-> 50.0).
        assert_eq!(p.reached_at, Some(14));

        let rising: Vec<f64> = (1..=20).map(|e| e as f64).collect();
        let p = Plateau::of(&rising).unwrap();
        assert_eq!(p.verdict, Verdict::StillRising);
        assert!((p.rise - 5.0).abs() < 1e-9);
        assert_eq!(p.reached_at, None);

        let peaked: Vec<f64> = (1..=20)
            .map(|e| if e <= 10 { 60.0 } else { 40.0 })
            .collect();
        assert_eq!(Plateau::of(&peaked).unwrap().verdict, Verdict::PastItsPeak);

        assert_eq!(Plateau::of(&[1.0; 7]).unwrap().verdict, Verdict::TooShort);
        assert_eq!(Plateau::of(&[1.0; 4]), None);
    }

    #[test]
    fn a_resumed_runs_repeated_epoch_counts_once() {
        let mut c = Curves::default();
        for e in 1..=10 {
            c.eval.push((e as f64, 10.0));
        }
        c.eval.push((10.0, 10.0)); // logged again after a resume
        assert_eq!(Plateau::of_curves(&c).unwrap().epochs, 10);
    }
}
