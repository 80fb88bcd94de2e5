//! `pdt report runs/NAME`: the per-job summaries of an experiment as the paper's Table 1.
//!
//! Rows are datasets, columns method x label size; a cell is the mean over seeds of the
//! protocol's score (the mean of the last five epochs' evaluations, for every method)
//! with a 95% confidence interval (Student t, n - 1 degrees of freedom). Two normalisations,
//! each its own table: the paper's (the return over the dataset's best trajectory return) and
//! D4RL's. The paper's own number stands beside each cell where Table 1 has one. In each row,
//! the best method at each label size is bold, as the paper marks it.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;

use pdt_data::Subset;
use pdt_lab::error::{LabError, Result};
use pdt_lab::experiment::{Method, Plan, labels_name};

use crate::scores::{JobScore, Stat, scores};

/// A column: a method at a label size (BC: none).
pub type Column = (Method, Option<Subset>);

/// A table's cells by (dataset, column).
pub type Cells = BTreeMap<(String, Column), Stat>;

/// The table's cells, for both normalisations.
#[derive(Clone, Debug, Serialize)]
pub struct Table {
    pub datasets: Vec<String>,
    /// Each dataset's name in the paper's Table 1 (what a registry dataset regenerates).
    pub paper: BTreeMap<String, String>,
    /// Some of the rows are pdt's regenerations, not D4RL's files.
    pub regenerated: bool,
    pub columns: Vec<Column>,
    pub d4rl: Cells,
    /// As the paper prints it: a fraction of the dataset's best return.
    pub dataset: Cells,
}

impl Table {
    pub fn of(plan: &Plan, scores: &[JobScore]) -> Table {
        let x = &plan.experiment;
        let datasets: Vec<String> = x.datasets.iter().map(|d| d.name.clone()).collect();
        let paper = x
            .datasets
            .iter()
            .filter_map(|d| Some((d.name.clone(), d.paper.clone()?)))
            .collect();
        let regenerated = x.datasets.iter().any(|d| d.regenerated());
        let mut columns: Vec<Column> = Vec::new();
        for &m in &x.methods {
            match m.labelled() {
                true => columns.extend(x.labels.iter().map(|&l| (m, Some(l)))),
                false => columns.push((m, None)),
            }
        }
        let mut d4rl = BTreeMap::new();
        let mut dataset = BTreeMap::new();
        for d in &datasets {
            for &c in &columns {
                let of = |f: &dyn Fn(&JobScore) -> Option<f64>| {
                    let xs: Vec<f64> = scores
                        .iter()
                        .filter(|s| &s.dataset == d && (s.method, s.labels) == c)
                        .filter_map(f)
                        .collect();
                    Stat::of(&xs)
                };
                if let Some(s) = of(&|s| Some(s.d4rl)) {
                    d4rl.insert((d.clone(), c), s);
                }
                if let Some(s) = of(&|s| s.dataset_normalized) {
                    dataset.insert((d.clone(), c), s);
                }
            }
        }
        Table {
            datasets,
            paper,
            regenerated,
            columns,
            d4rl,
            dataset,
        }
    }

    /// `table.md`: both tables, the paper's number in brackets beside each cell it has.
    pub fn markdown(&self, title: &str) -> String {
        let mut s = format!("# {title}\n\n");
        let parts: [(&str, &Cells, bool); 2] = [
            (
                "Score over the dataset's best trajectory return (the paper's Table 1); the paper's number in brackets",
                &self.dataset,
                true,
            ),
            ("D4RL-normalized score (x100)", &self.d4rl, false),
        ];
        for (heading, cells, paper) in parts {
            let _ = writeln!(s, "## {heading}\n");
            let header: Vec<String> = self.columns.iter().map(|c| column_name(*c)).collect();
            let _ = writeln!(s, "| dataset | {} |", header.join(" | "));
            let _ = writeln!(s, "|---|{}", "---:|".repeat(header.len()));
            for d in &self.datasets {
                let best = best_methods(cells, d, &self.columns);
                let row: Vec<String> = self
                    .columns
                    .iter()
                    .map(|&c| {
                        let Some(st) = cells.get(&(d.clone(), c)) else {
                            return "—".into();
                        };
                        let digits = if paper { 2 } else { 1 };
                        let mut cell = match st.ci95 {
                            Some(ci) => format!("{:.digits$} ± {:.digits$}", st.mean, ci),
                            None => format!("{:.digits$}", st.mean),
                        };
                        if best.contains(&c) {
                            cell = format!("**{cell}**");
                        }
                        if paper && let Some(p) = self.paper_score(d, c) {
                            let _ = write!(cell, " [{p:.2}]");
                        }
                        cell
                    })
                    .collect();
                let _ = writeln!(s, "| {d} | {} |", row.join(" | "));
            }
            s.push('\n');
        }
        let seeds = self
            .d4rl
            .values()
            .map(|st| st.n)
            .fold(None, |m: Option<(usize, usize)>, n| {
                Some(m.map_or((n, n), |(a, b)| (a.min(n), b.max(n))))
            });
        let _ = writeln!(
            s,
            "Mean over seeds ({}) ± the 95% confidence interval (Student t); bold: the best \
             method at each label size in the row. The paper's numbers are its Table 1's \
             (D4RL's data; its PDT cells are means over its own seeds, and its PDT is Eq. 2, \
             `pdt-joint` here: they stand beside both PDT columns).",
            match seeds {
                Some((a, b)) if a == b => format!("{a} per cell"),
                Some((a, b)) => format!("{a}-{b} per cell"),
                None => "none yet".into(),
            }
        );
        if self.regenerated {
            let _ = writeln!(
                s,
                "\nRows named `pdt/...` are pdt's regenerations of D4RL's datasets in MuJoCo \
                 (`pdt datasets`), not D4RL's files: the same recipe, other data. The bracketed \
                 numbers are the paper's on D4RL's files, for orientation, not a like-for-like \
                 comparison."
            );
        }
        s
    }

    /// The paper's number for a cell of `dataset`, read under its name in the paper.
    fn paper_score(&self, dataset: &str, (method, labels): Column) -> Option<f64> {
        paper_score(self.paper.get(dataset)?, method, labels)
    }

    /// `table.csv`: one line per cell.
    pub fn csv(&self) -> String {
        let mut s = String::from(
            "dataset,method,labels,seeds,dataset_normalized_mean,dataset_normalized_ci95,d4rl_normalized_mean,d4rl_normalized_ci95,paper\n",
        );
        let num = |x: Option<f64>| x.map_or(String::new(), |v| format!("{v:.6}"));
        for d in &self.datasets {
            for &c in &self.columns {
                let key = (d.clone(), c);
                let (a, b) = (self.dataset.get(&key), self.d4rl.get(&key));
                let n = b.map_or(0, |s| s.n);
                let _ = writeln!(
                    s,
                    "{d},{},{},{n},{},{},{},{},{}",
                    c.0,
                    c.1.map_or("pool".into(), labels_name),
                    num(a.map(|s| s.mean)),
                    num(a.and_then(|s| s.ci95)),
                    num(b.map(|s| s.mean)),
                    num(b.and_then(|s| s.ci95)),
                    num(self.paper_score(d, c)),
                );
            }
        }
        s
    }
}

fn column_name((m, l): Column) -> String {
    match l {
        Some(l) => format!("{} {}", m.label(), labels_name(l)),
        None => format!("{} (pool)", m.label()),
    }
}

/// The columns holding the row's best mean at each label size (BC counts at every size: it
/// needs no labels).
fn best_methods(
    cells: &BTreeMap<(String, Column), Stat>,
    d: &str,
    columns: &[Column],
) -> Vec<Column> {
    let mut best = Vec::new();
    let sizes: Vec<Subset> = columns.iter().filter_map(|c| c.1).collect();
    for size in sizes
        .iter()
        .copied()
        .collect::<std::collections::BTreeSet<_>>()
    {
        let group: Vec<(Column, f64)> = columns
            .iter()
            .filter(|c| c.1 == Some(size) || c.1.is_none())
            .filter_map(|&c| cells.get(&(d.to_string(), c)).map(|s| (c, s.mean)))
            .collect();
        if group.len() < 2 {
            continue;
        }
        let top = group.iter().map(|g| g.1).fold(f64::NEG_INFINITY, f64::max);
        best.extend(
            group
                .iter()
                .filter(|g| g.1 == top && g.0.1.is_some())
                .map(|g| g.0),
        );
    }
    best
}

/// The paper's Table 1 (scores over the dataset's best return): BC, DT, PDT, CQL, CQL+BC at
/// full, 25 and 10 labelled trajectories.
pub fn paper_score(dataset: &str, method: Method, labels: Option<Subset>) -> Option<f64> {
    // (dataset, BC, [DT; full 25 10], [PDT], [CQL], [CQL+BC])
    type Row = (&'static str, f64, [f64; 3], [f64; 3], [f64; 3], [f64; 3]);
    const TABLE: [Row; 10] = [
        (
            "halfcheetah-medium-replay-v2",
            0.85,
            [0.82, 0.54, 0.13],
            [0.79, 0.80, 0.55],
            [1.05, 0.80, -0.09],
            [1.02, 0.93, 0.82],
        ),
        (
            "halfcheetah-medium-v2",
            0.93,
            [0.94, 0.89, 0.84],
            [0.92, 0.91, 0.93],
            [1.00, 0.92, 0.83],
            [1.00, 0.96, 0.92],
        ),
        (
            "halfcheetah-medium-expert-v2",
            0.63,
            [0.74, 0.41, 0.33],
            [0.75, 0.75, 0.63],
            [0.26, 0.27, 0.34],
            [0.50, 0.42, 0.43],
        ),
        (
            "hopper-medium-replay-v2",
            0.24,
            [0.50, 0.20, 0.21],
            [0.34, 0.17, 0.02],
            [0.80, 0.03, 0.09],
            [0.55, 0.12, 0.17],
        ),
        (
            "hopper-medium-v2",
            0.43,
            [0.54, 0.44, 0.40],
            [0.55, 0.36, 0.56],
            [0.64, 0.54, 0.57],
            [0.61, 0.57, 0.56],
        ),
        (
            "hopper-medium-expert-v2",
            0.40,
            [0.44, 0.32, 0.32],
            [0.59, 0.45, 0.48],
            [0.59, 0.38, 0.41],
            [0.62, 0.50, 0.28],
        ),
        (
            "walker2d-medium-replay-v2",
            0.69,
            [0.48, 0.17, 0.08],
            [0.13, 0.15, 0.20],
            [0.80, 0.05, 0.03],
            [0.76, 0.04, 0.02],
        ),
        (
            "walker2d-medium-v2",
            0.70,
            [0.80, 0.56, 0.30],
            [0.78, 0.77, 0.44],
            [0.83, 0.04, 0.02],
            [0.80, 0.80, 0.80],
        ),
        (
            "walker2d-medium-expert-v2",
            0.89,
            [0.97, 0.62, 0.22],
            [0.99, 0.98, 0.97],
            [0.85, 0.63, 0.48],
            [0.92, 0.86, 0.75],
        ),
        (
            "kitchen-partial-v0",
            0.00,
            [0.39, 0.31, 0.25],
            [0.57, 0.19, 0.51],
            [0.50, 0.25, 0.25],
            [0.17, 0.00, 0.10],
        ),
    ];
    let row = TABLE.iter().find(|r| r.0 == dataset)?;
    let at = |v: &[f64; 3]| match labels? {
        Subset::All => Some(v[0]),
        Subset::Count(25) => Some(v[1]),
        Subset::Count(10) => Some(v[2]),
        _ => None,
    };
    match method {
        Method::Bc => Some(row.1),
        Method::Dt => at(&row.2),
        // The paper's PDT is Eq. 2 (`pdt-joint`); pdt's default stands beside it.
        Method::Pdt | Method::PdtJoint => at(&row.3),
        Method::Cql => at(&row.4),
        Method::CqlBc => at(&row.5),
        _ => None,
    }
}

/// What a report's figures say of its data: pdt's regenerations never pass for D4RL's files.
pub fn data_note(plan: &Plan) -> &'static str {
    let ds = &plan.experiment.datasets;
    match ds.iter().filter(|d| d.regenerated()).count() {
        0 => "",
        n if n == ds.len() => "pdt's regenerated data",
        _ => "partly pdt's regenerated data",
    }
}

/// What [`write`] wrote.
#[derive(Clone, Debug, Serialize)]
pub struct ReportFiles {
    pub table_md: PathBuf,
    pub table_csv: PathBuf,
    pub fig2_png: PathBuf,
    pub fig2_svg: PathBuf,
    /// The same aggregates as grouped bars (Figure 4's form).
    pub bars_png: PathBuf,
    pub bars_svg: PathBuf,
    /// `curves/JOB-ID.png` drawn.
    pub curves: usize,
    /// The plateau rule's verdict on each curve (docs/BUDGET.md).
    pub plateau_md: PathBuf,
    /// The jobs whose curves the rule calls still rising.
    pub still_rising: Vec<String>,
    /// Each PDT against the baselines, and pdt against `pdt-joint`, at each label size.
    pub paired_md: PathBuf,
    pub paired: Vec<crate::paired::Comparison>,
    pub jobs_scored: usize,
    pub jobs_with_a_score: usize,
}

/// Writes `table.md`, `table.csv`, `fig2.png|svg`, `bars.png|svg`, `curves/*.png`,
/// `plateau.md` (the plateau rule's verdict on every curve) and `paired.md` (the paired tests)
/// into the experiment's directory, together: every one is written first, and they replace the
/// earlier report only once all are, so a failure part-way (a full disk) leaves that report
/// whole.
pub fn write(root: &Path) -> Result<(ReportFiles, Table)> {
    let plan = Plan::read(root)?;
    let scores = scores(&plan)?;
    let table = Table::of(&plan, &scores);
    let paired = crate::paired::comparisons(&scores, &plan.experiment.labels);
    let group = pdt_data::OutputGroup::new(root, "report")?;
    let at = |name: &str| group.dir().join(name);
    let text = |name: &str, bytes: &[u8]| {
        std::fs::write(at(name), bytes).map_err(|e| LabError::io(&at(name), e))
    };
    let (drawn, curves) = (|| {
        text("table.md", table.markdown(&plan.experiment.name).as_bytes())?;
        text("table.csv", table.csv().as_bytes())?;
        let lines = crate::figure::fig2_lines(&plan, &scores);
        let labels = &plan.experiment.labels;
        let data = data_note(&plan);
        crate::figure::write_fig2(&lines, labels, data, &at("fig2.png"), &at("fig2.svg"))?;
        crate::figure::write_bars(&lines, labels, data, &at("bars.png"), &at("bars.svg"))?;
        let (drawn, rows) = crate::figure::write_curves(&plan, &at("curves"))?;
        text(
            "plateau.md",
            crate::plateau::markdown(&plan.experiment.name, &rows).as_bytes(),
        )?;
        text(
            "paired.md",
            crate::paired::markdown(&plan.experiment.name, &paired).as_bytes(),
        )?;
        Ok((drawn, rows))
    })()
    // Told of the files the user will see, not the temporary directory they never do.
    .map_err(|e| match e {
        LabError::Io { path, detail } => LabError::Io {
            path: group.named(&path),
            detail,
        },
        e => e,
    })?;
    group.commit()?;
    Ok((
        ReportFiles {
            table_md: root.join("table.md"),
            table_csv: root.join("table.csv"),
            fig2_png: root.join("fig2.png"),
            fig2_svg: root.join("fig2.svg"),
            bars_png: root.join("bars.png"),
            bars_svg: root.join("bars.svg"),
            curves: drawn,
            plateau_md: root.join("plateau.md"),
            still_rising: curves
                .iter()
                .filter(|r| {
                    r.plateau
                        .as_ref()
                        .is_some_and(|p| p.verdict == crate::plateau::Verdict::StillRising)
                })
                .map(|r| r.job.clone())
                .collect(),
            paired_md: root.join("paired.md"),
            paired,
            jobs_scored: scores.len(),
            jobs_with_a_score: plan.jobs.iter().filter(|j| j.cell.is_some()).count(),
        },
        table,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_papers_numbers_are_read_by_label_size() {
        let p = |m, l| paper_score("walker2d-medium-v2", m, l);
        assert_eq!(p(Method::Pdt, Some(Subset::Count(10))), Some(0.44));
        assert_eq!(p(Method::CqlBc, Some(Subset::All)), Some(0.80));
        assert_eq!(p(Method::Bc, None), Some(0.70));
        assert_eq!(p(Method::Pdt, Some(Subset::Count(5))), None);
        assert_eq!(paper_score("hopper-medium-replay", Method::Pdt, None), None);
        // Kitchen, where the paper has PDT ahead at 10 labels and CQL+BC collapse.
        let k = |m, l| paper_score("kitchen-partial-v0", m, Some(l));
        assert_eq!(k(Method::Pdt, Subset::Count(10)), Some(0.51));
        assert_eq!(k(Method::CqlBc, Subset::Count(25)), Some(0.00));
    }
}
