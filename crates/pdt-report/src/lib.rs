//! # pdt-report
//!
//! What an experiment's results look like: the paper's tables and figures from the typed
//! results of its jobs (pdt-job's `JobResult` in each `summary.json`).
//! - [`scores`]: each scored job's protocol score, and [`Stat`](scores::Stat), the mean and
//!   95% interval over seeds.
//! - [`report`]: `pdt report runs/NAME`: Table 1 as Markdown and CSV, the paper's numbers
//!   beside; [`figure`]: Figure 2, the bar charts and each job's curves (plotters).
//! - [`plateau`]: the budget study's rule, whether each job had stopped improving.
//! - [`paired`]: paired t-tests and sign tests between methods, at each label size.
//! - [`rtg_map`]: Figure 3 (right), the RTG head's value of each maze cell (`pdt rtg-map`).

pub mod figure;
pub mod paired;
pub mod plateau;
pub mod report;
pub mod rtg_map;
pub mod scores;

pub use report::{ReportFiles, Table, write};
