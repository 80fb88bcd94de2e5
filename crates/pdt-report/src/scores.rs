//! Each scored job's result, read typed from its `summary.json`, and the statistics over
//! seeds every table and figure shows.

use std::collections::BTreeMap;
use std::path::Path;

use pdt_data::Subset;
use pdt_lab::error::{LabError, Result};
use pdt_lab::experiment::{Method, Plan, files};
use serde::Serialize;

/// One scored job.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct JobScore {
    pub job: String,
    pub dataset: String,
    pub method: Method,
    pub labels: Option<Subset>,
    pub seed: u64,
    pub d4rl: f64,
    /// Over the dataset's best trajectory return, as a fraction (the paper's Table 1).
    pub dataset_normalized: Option<f64>,
}

/// The scores of every job of the plan that has a summary.
pub fn scores(plan: &Plan) -> Result<Vec<JobScore>> {
    let mut out = Vec::new();
    let mut returns = Vec::new();
    for job in &plan.jobs {
        let Some(cell) = &job.cell else { continue };
        let path = plan.job_dir(job).join(files::SUMMARY);
        let Ok(bytes) = std::fs::read(&path) else {
            continue;
        };
        let result: pdt_job::JobResult = serde_json::from_slice(&bytes)
            .map_err(|e| LabError::io(&path, format!("not a job's result: {e}")))?;
        // Every method's run carries the protocol's score.
        let s = result
            .score()
            .ok_or_else(|| LabError::io(&path, "no protocol score in the summary"))?;
        returns.push(s.return_mean);
        out.push(JobScore {
            job: job.id.clone(),
            dataset: cell.dataset.clone(),
            method: cell.method,
            labels: cell.labels,
            seed: cell.seed,
            d4rl: s.d4rl_normalized_mean,
            dataset_normalized: s.dataset_normalized_mean,
        });
    }
    fill_dataset_normalized(&mut out, &returns, |dataset| best_return(plan, dataset));
    Ok(out)
}

/// A reward-free policy (BC) does not know its data's best return. The labelled jobs of the same
/// dataset scored against it (their `return / dataset_normalized`), so the table is the same on a
/// machine without the dataset (results restored from a publication); failing those, the
/// dataset's manifest.
fn fill_dataset_normalized(
    scores: &mut [JobScore],
    returns: &[f64],
    manifest: impl Fn(&str) -> Option<f64>,
) {
    let mut best: BTreeMap<String, Option<f64>> = BTreeMap::new();
    for (s, ret) in scores.iter().zip(returns) {
        if let Some(dn) = s.dataset_normalized.filter(|dn| *dn != 0.0) {
            best.entry(s.dataset.clone()).or_insert(Some(ret / dn));
        }
    }
    for (s, ret) in scores.iter_mut().zip(returns) {
        if s.dataset_normalized.is_none() {
            let b = *best
                .entry(s.dataset.clone())
                .or_insert_with(|| manifest(&s.dataset));
            s.dataset_normalized = b.filter(|b| *b > 0.0).map(|b| ret / b);
        }
    }
}

/// The best trajectory return of one of the plan's datasets, from its manifest.
fn best_return(plan: &Plan, dataset: &str) -> Option<f64> {
    let d = plan
        .experiment
        .datasets
        .iter()
        .find(|d| d.name == dataset)?;
    let dir = pdt_collect::registry::resolve(Path::new(&d.arg)).ok()?;
    let bytes = std::fs::read(dir.join("manifest.json")).ok()?;
    let m: serde_json::Value = serde_json::from_slice(&bytes).ok()?;
    m.get("return")?.get("max")?.as_f64()
}

/// Mean and 95% half-width over seeds.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Stat {
    pub n: usize,
    pub mean: f64,
    /// `None` for a single seed.
    pub ci95: Option<f64>,
}

impl Stat {
    pub fn of(xs: &[f64]) -> Option<Stat> {
        let (mean, var) = mean_var(xs)?;
        let n = xs.len();
        let ci95 = var.map(|var| t975(n - 1) * (var / n as f64).sqrt());
        Some(Stat { n, mean, ci95 })
    }
}

/// The mean of `xs` and their sample variance (over n - 1; none for a single value).
pub fn mean_var(xs: &[f64]) -> Option<(f64, Option<f64>)> {
    let n = xs.len();
    if n == 0 {
        return None;
    }
    let mean = xs.iter().sum::<f64>() / n as f64;
    let var = (n > 1).then(|| xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1) as f64);
    Some((mean, var))
}

/// Student t's 0.975 quantile for `df` degrees of freedom.
pub fn t975(df: usize) -> f64 {
    const T: [f64; 30] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160,
        2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056,
        2.052, 2.048, 2.045, 2.042,
    ];
    match df {
        0 => f64::NAN,
        1..=30 => T[df - 1],
        // Cornish-Fisher's first term beyond the normal's 1.96: within 1e-3 from 30 on.
        _ => 1.959964 + (1.959964f64.powi(3) + 1.959964) / (4.0 * df as f64),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_interval_is_students() {
        // Three seeds: mean 2, sd 1, t(2) = 4.303.
        let s = Stat::of(&[1.0, 2.0, 3.0]).expect("a stat");
        assert_eq!(s.mean, 2.0);
        assert!((s.ci95.expect("an interval") - 4.303 / 3f64.sqrt()).abs() < 1e-12);
        assert_eq!(Stat::of(&[5.0]).expect("a stat").ci95, None);
        assert!((t975(100) - 1.984).abs() < 2e-3);
    }

    #[test]
    fn a_reward_free_policy_is_scored_against_the_best_return_its_labelled_siblings_used() {
        let job = |dataset: &str, method, dn| JobScore {
            job: format!("{dataset}-{method:?}"),
            dataset: dataset.into(),
            method,
            labels: None,
            seed: 0,
            d4rl: 0.0,
            dataset_normalized: dn,
        };
        let mut s = vec![
            job("a", Method::Bc, None),
            job("a", Method::Pdt, Some(0.5)),
            job("b", Method::Bc, None),
            job("c", Method::Bc, None),
        ];
        // Dataset a's best return is 300 / 0.5; b has only its manifest; c has neither.
        let manifest = |d: &str| (d == "b").then_some(400.0);
        fill_dataset_normalized(&mut s, &[150.0, 300.0, 100.0, 100.0], manifest);
        let dn: Vec<_> = s.iter().map(|s| s.dataset_normalized).collect();
        assert_eq!(dn, [Some(0.25), Some(0.5), Some(0.25), None]);
    }
}
