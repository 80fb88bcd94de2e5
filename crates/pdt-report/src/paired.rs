//! Paired comparisons of two methods at each label size (`paired.md`).
//!
//! A pair is one (dataset, seed) both methods ran: the same labelled trajectories, the same
//! pre-training where both fine-tune, the same evaluation starts (pdt-lab's seed streams). On
//! the pairs' differences, A - B in D4RL points:
//! - a **paired t-test**: mean difference, its 95% interval, two-sided p;
//! - a **sign test across datasets**: each dataset's mean difference over its seeds counts as a
//!   win or a loss for A (exact ties are dropped), two-sided exact binomial p under "either is as
//!   likely to be better".
//!
//! BC has no label size (it trains on the reward-free pool): it is compared at every one.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use pdt_data::Subset;
use pdt_lab::experiment::Method;
use serde::Serialize;
use statrs::distribution::{Binomial, ContinuousCDF, DiscreteCDF, StudentsT};

use crate::scores::{JobScore, Stat, mean_var};

/// The comparisons the table is read by: each PDT against each baseline, and pdt's default
/// against the paper's Eq. 2.
pub const COMPARISONS: [(Method, Method); 7] = [
    (Method::Pdt, Method::Dt),
    (Method::Pdt, Method::Bc),
    (Method::Pdt, Method::CqlBc),
    (Method::PdtJoint, Method::Dt),
    (Method::PdtJoint, Method::Bc),
    (Method::PdtJoint, Method::CqlBc),
    (Method::Pdt, Method::PdtJoint),
];

/// A against B at one label size.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Comparison {
    pub a: Method,
    pub b: Method,
    pub labels: Subset,
    /// (dataset, seed) pairs both ran.
    pub pairs: usize,
    /// Mean of A - B over the pairs, with its 95% half-width (none for one pair).
    pub diff: Stat,
    /// Two-sided p of the paired t-test (none under two pairs or with no spread).
    pub p_t: Option<f64>,
    /// Datasets where A's mean beat B's, and where it lost.
    pub wins: usize,
    pub losses: usize,
    /// Two-sided exact sign-test p over those datasets (none without any).
    pub p_sign: Option<f64>,
}

/// Every comparison of [`COMPARISONS`] whose two methods have pairs at a label size of
/// `labels`, in that order.
pub fn comparisons(scores: &[JobScore], labels: &[Subset]) -> Vec<Comparison> {
    let mut out = Vec::new();
    for &l in labels {
        for (a, b) in COMPARISONS {
            if let Some(c) = compare(scores, a, b, l) {
                out.push(c);
            }
        }
    }
    out
}

/// A's and B's scores at `labels`, paired by (dataset, seed).
fn compare(scores: &[JobScore], a: Method, b: Method, labels: Subset) -> Option<Comparison> {
    let at = |m: Method| -> BTreeMap<(&str, u64), f64> {
        scores
            .iter()
            .filter(|s| s.method == m && s.labels.is_none_or(|l| l == labels))
            .map(|s| ((s.dataset.as_str(), s.seed), s.d4rl))
            .collect()
    };
    let (sa, sb) = (at(a), at(b));
    let diffs: Vec<((&str, u64), f64)> = sa
        .iter()
        .filter_map(|(k, x)| sb.get(k).map(|y| (*k, x - y)))
        .collect();
    let values: Vec<f64> = diffs.iter().map(|(_, d)| *d).collect();
    let diff = Stat::of(&values)?;
    let mut by_dataset: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
    for ((dataset, _), d) in &diffs {
        by_dataset.entry(dataset).or_default().push(*d);
    }
    let means = by_dataset
        .values()
        .map(|d| d.iter().sum::<f64>() / d.len() as f64);
    let (wins, losses) = means.fold((0, 0), |(w, l), m| match m {
        m if m > 0.0 => (w + 1, l),
        m if m < 0.0 => (w, l + 1),
        _ => (w, l),
    });
    Some(Comparison {
        a,
        b,
        labels,
        pairs: values.len(),
        p_t: paired_t_p(&values),
        diff,
        wins,
        losses,
        p_sign: sign_test_p(wins, losses),
    })
}

/// Two-sided p of the one-sample t-test of `d`'s mean against 0.
pub fn paired_t_p(d: &[f64]) -> Option<f64> {
    let (mean, var) = mean_var(d)?;
    let var = var.filter(|v| *v > 0.0 && v.is_finite())?;
    let n = d.len();
    let t = mean / (var / n as f64).sqrt();
    let dist = StudentsT::new(0.0, 1.0, (n - 1) as f64).ok()?;
    Some((2.0 * dist.cdf(-t.abs())).min(1.0))
}

/// Two-sided exact binomial p of `wins` against `losses` under p = 1/2.
pub fn sign_test_p(wins: usize, losses: usize) -> Option<f64> {
    let n = (wins + losses) as u64;
    if n == 0 {
        return None;
    }
    let dist = Binomial::new(0.5, n).ok()?;
    Some((2.0 * dist.cdf(wins.min(losses) as u64)).min(1.0))
}

/// `paired.md`: one table, label size by label size.
pub fn markdown(experiment: &str, comparisons: &[Comparison]) -> String {
    let mut s = format!("# {experiment}: paired comparisons\n\n");
    s.push_str(
        "A - B in D4RL-normalized points over the (dataset, seed) pairs both methods ran: each \
         pair shares its labelled trajectories, its pre-training where both fine-tune, and its \
         evaluation starts. t: the paired t-test's two-sided p. Sign: each dataset's mean \
         difference over its seeds is a win or a loss for A; the exact two-sided binomial p \
         over those datasets. BC trains on the reward-free pool and is compared at every label \
         size.\n\n",
    );
    if comparisons.is_empty() {
        s.push_str("No two methods share a (dataset, seed) yet.\n");
        return s;
    }
    s.push_str(
        "| labels | A vs B | pairs | A - B [95% CI] | t p | datasets A better / worse | sign p |\n",
    );
    s.push_str("|---|---|---:|---|---:|---:|---:|\n");
    let p = |p: Option<f64>| p.map_or("-".to_string(), |p| format!("{p:.3}"));
    for c in comparisons {
        let ci = c.diff.ci95.map_or(String::new(), |h| {
            format!(" [{:+.1}, {:+.1}]", c.diff.mean - h, c.diff.mean + h)
        });
        let _ = writeln!(
            s,
            "| {} | {} vs {} | {} | {:+.1}{ci} | {} | {} / {} | {} |",
            c.labels,
            c.a,
            c.b,
            c.pairs,
            c.diff.mean,
            p(c.p_t),
            c.wins,
            c.losses,
            p(c.p_sign)
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn score(
        dataset: &str,
        method: Method,
        labels: Option<Subset>,
        seed: u64,
        d4rl: f64,
    ) -> JobScore {
        JobScore {
            job: format!("{method}-{dataset}-{seed}"),
            dataset: dataset.into(),
            method,
            labels,
            seed,
            d4rl,
            dataset_normalized: None,
        }
    }

    #[test]
    fn the_t_test_and_the_sign_test_match_their_textbook_values() {
        // d = 1, 2, 3: t = 2 / (1 / sqrt 3) = 3.464, df 2: two-sided p = 0.0742.
        let p = paired_t_p(&[1.0, 2.0, 3.0]).expect("a p");
        assert!((p - 0.07418).abs() < 1e-4, "{p}");
        assert_eq!(paired_t_p(&[1.0]), None);
        assert_eq!(paired_t_p(&[2.0, 2.0]), None, "no spread");
        // 9 of 9 datasets: 2 / 2^9; 5 of 9: 1.
        assert!((sign_test_p(9, 0).unwrap() - 2.0 / 512.0).abs() < 1e-12);
        assert!((sign_test_p(0, 9).unwrap() - 2.0 / 512.0).abs() < 1e-12);
        assert_eq!(sign_test_p(5, 4), Some(1.0));
        // 7 of 9: 2 * (1 + 9 + 36) / 512 = 0.1797.
        assert!((sign_test_p(7, 2).unwrap() - 92.0 / 512.0).abs() < 1e-12);
        assert_eq!(sign_test_p(0, 0), None);
    }

    #[test]
    fn pairs_are_matched_by_dataset_and_seed_and_bc_at_every_label_size() {
        let ten = Subset::Count(10);
        let all = Subset::All;
        let mut s = Vec::new();
        for (i, ds) in ["a", "b", "c"].into_iter().enumerate() {
            for seed in 0..3 {
                let x = (i * 10 + seed as usize) as f64;
                s.push(score(ds, Method::Pdt, Some(ten), seed, x + 2.0));
                s.push(score(ds, Method::Pdt, Some(all), seed, x + 5.0));
                s.push(score(
                    ds,
                    Method::Dt,
                    Some(ten),
                    seed,
                    x + if ds == "c" { 3.0 } else { 0.0 },
                ));
                s.push(score(ds, Method::Bc, None, seed, x));
            }
        }
        // A DT seed with no PDT partner is left out of the pairs.
        s.push(score("a", Method::Dt, Some(ten), 7, 100.0));
        let c = comparisons(&s, &[ten, all]);
        let find = |a, b, l| c.iter().find(|c| (c.a, c.b, c.labels) == (a, b, l));
        let vs_dt = find(Method::Pdt, Method::Dt, ten).expect("pdt vs dt at 10");
        assert_eq!(vs_dt.pairs, 9);
        assert_eq!((vs_dt.wins, vs_dt.losses), (2, 1));
        assert!((vs_dt.diff.mean - (6.0 * 2.0 - 3.0) / 9.0).abs() < 1e-12);
        assert!(
            find(Method::Pdt, Method::Dt, all).is_none(),
            "no DT at all labels"
        );
        let vs_bc = find(Method::Pdt, Method::Bc, all).expect("BC pairs at every size");
        assert_eq!((vs_bc.pairs, vs_bc.wins, vs_bc.losses), (9, 3, 0));
        assert_eq!(vs_bc.p_t, None, "a constant difference has no spread");
        assert!((vs_bc.p_sign.unwrap() - 0.25).abs() < 1e-12);
        assert!(find(Method::PdtJoint, Method::Dt, ten).is_none());
        let md = markdown("t", &c);
        assert!(md.contains("| 10 | pdt vs dt | 9 | +1.0 ["), "{md}");
    }
}
