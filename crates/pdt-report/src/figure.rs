//! Figure 2: the aggregate normalized score against the number of labelled trajectories, one
//! line per method with its 95% band over seeds (`fig2.png`, `fig2.svg`, drawn with plotters);
//! the same aggregates as grouped bars, Figure 4's form (`bars.png`, `bars.svg`: for
//! `fig4-freeze.toml` this is Figure 4); and each job's learning curves (`curves/JOB-ID.png`).
//!
//! A point is, for one method and label size, the mean over seeds of the seed's aggregate: the
//! mean over the experiment's datasets of its score over the dataset's best trajectory return
//! (the paper's normalisation; Figure 2 averages every task the same way). BC needs no labels:
//! one flat line. A seed that lacks a dataset's score is left out of that point.

use std::collections::BTreeMap;
use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;
use serde::Serialize;

use pdt_data::Subset;
use pdt_lab::error::{LabError, Result};
use pdt_lab::experiment::{Method, Plan, labels_name};

use crate::rtg_map::RtgMap;
use crate::scores::{JobScore, Stat};

/// One method's line.
#[derive(Clone, Debug, Serialize)]
pub struct Line {
    pub method: Method,
    /// Per label size (the experiment's order): the aggregate over datasets, over seeds.
    pub points: Vec<(Subset, Stat)>,
}

/// The lines of Figure 2.
pub fn fig2_lines(plan: &Plan, scores: &[JobScore]) -> Vec<Line> {
    let x = &plan.experiment;
    let datasets = x.datasets.len();
    let mut lines = Vec::new();
    for &method in &x.methods {
        let mut points = Vec::new();
        for &labels in &x.labels {
            let want = method.labelled().then_some(labels);
            // seed -> the datasets' scores
            let mut by_seed: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
            for s in scores
                .iter()
                .filter(|s| s.method == method && s.labels == want)
            {
                if let Some(v) = s.dataset_normalized {
                    by_seed.entry(s.seed).or_default().push(v);
                }
            }
            let aggregates: Vec<f64> = by_seed
                .values()
                .filter(|v| v.len() == datasets)
                .map(|v| v.iter().sum::<f64>() / v.len() as f64)
                .collect();
            if let Some(stat) = Stat::of(&aggregates) {
                points.push((labels, stat));
            }
        }
        if !points.is_empty() {
            lines.push(Line { method, points });
        }
    }
    lines
}

static FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The bundled font always parses (a test draws with it).
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// Draws one figure into `png` and `svg`, each under a temporary name renamed when complete.
macro_rules! png_and_svg {
    ($png:expr, $svg:expr, $size:expr, |$area:ident| $draw:expr) => {{
        register_font();
        let (png, svg): (&Path, &Path) = ($png, $svg);
        let tmp_png = png.with_extension("partial.png");
        let tmp_svg = svg.with_extension("partial.svg");
        {
            let $area = BitMapBackend::new(&tmp_png, $size).into_drawing_area();
            $draw.map_err(|e| LabError::io(png, e))?;
        }
        {
            let $area = SVGBackend::new(&tmp_svg, $size).into_drawing_area();
            $draw.map_err(|e| LabError::io(svg, e))?;
        }
        std::fs::rename(&tmp_png, png).map_err(|e| LabError::io(png, e))?;
        std::fs::rename(&tmp_svg, svg).map_err(|e| LabError::io(svg, e))?;
        Ok(())
    }};
}

/// Writes Figure 2 to `png` and `svg`; `data` says whose data it is, under the title.
pub fn write_fig2(
    lines: &[Line],
    sizes: &[Subset],
    data: &str,
    png: &Path,
    svg: &Path,
) -> Result<()> {
    let title = titled("Aggregate score against labelled trajectories", data);
    png_and_svg!(png, svg, (900, 600), |area| draw(
        area, lines, sizes, &title
    ))
}

/// `title`, with what the data is beside it when that needs saying.
fn titled(title: &str, data: &str) -> String {
    match data {
        "" => title.to_string(),
        d => format!("{title} ({d})"),
    }
}

/// Writes the aggregates as grouped bars (a group per label size, a bar per method, its 95%
/// interval as a whisker) to `png` and `svg`.
pub fn write_bars(
    lines: &[Line],
    sizes: &[Subset],
    data: &str,
    png: &Path,
    svg: &Path,
) -> Result<()> {
    let title = titled("Aggregate score by method", data);
    png_and_svg!(png, svg, (900, 600), |area| draw_bars(
        area, lines, sizes, &title
    ))
}

/// The lowest and highest ends of the points' intervals (0..1 with none).
fn extent(lines: &[Line]) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in lines.iter().flat_map(|l| &l.points) {
        let ci = p.1.ci95.unwrap_or(0.0);
        lo = lo.min(p.1.mean - ci);
        hi = hi.max(p.1.mean + ci);
    }
    match lo.is_finite() {
        true => (lo, hi),
        false => (0.0, 1.0),
    }
}

fn draw_bars<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    lines: &[Line],
    sizes: &[Subset],
    title: &str,
) -> std::result::Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    root.fill(&WHITE)?;
    let n = sizes.len().max(1);
    let (lo, hi) = extent(lines);
    let (lo, hi) = (lo.min(0.0), hi.max(0.0));
    let pad = ((hi - lo) * 0.08).max(0.02);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(64)
        .build_cartesian_2d(
            -0.5..(n as f64 - 0.5),
            (lo - pad.min(-lo + pad))..(hi + pad),
        )?;
    let names: Vec<String> = sizes.iter().map(|&l| labels_name(l)).collect();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n + 1)
        .x_label_formatter(&|x| group_name(&names, *x))
        .light_line_style(RGBColor(238, 238, 238))
        .x_desc("labelled trajectories")
        .y_desc("score / dataset's best return (mean over datasets)")
        .label_style(("sans-serif", 15))
        .draw()?;
    let width = 0.8 / lines.len().max(1) as f64;
    for (i, line) in lines.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        // BC needs no labels: its one value stands in every group.
        let bars: Vec<(f64, &Stat)> = (0..n)
            .filter_map(|g| {
                let stat = match line.method.labelled() {
                    true => line
                        .points
                        .iter()
                        .find(|(l, _)| *l == sizes[g])
                        .map(|p| &p.1),
                    false => line.points.first().map(|p| &p.1),
                };
                stat.map(|s| (g as f64 - 0.4 + (i as f64 + 0.5) * width, s))
            })
            .collect();
        chart
            .draw_series(bars.iter().map(|&(x, s)| {
                Rectangle::new(
                    [(x - 0.45 * width, 0.0), (x + 0.45 * width, s.mean)],
                    color.filled(),
                )
            }))?
            .label(line.method.label())
            .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 16, y + 6)], color.filled()));
        chart.draw_series(bars.iter().filter_map(|&(x, s)| {
            s.ci95.map(|ci| {
                PathElement::new(
                    vec![(x, s.mean - ci), (x, s.mean + ci)],
                    BLACK.stroke_width(2),
                )
            })
        }))?;
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .label_font(("sans-serif", 15))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()?;
    root.present()
}

fn draw<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    lines: &[Line],
    sizes: &[Subset],
    title: &str,
) -> std::result::Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    root.fill(&WHITE)?;
    let n = sizes.len().max(1);
    let pos = |l: Subset| sizes.iter().position(|&s| s == l).unwrap_or(0) as f64;
    let (lo, hi) = extent(lines);
    let pad = ((hi - lo) * 0.08).max(0.02);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(48)
        .y_label_area_size(64)
        .build_cartesian_2d(-0.25..(n as f64 - 0.75), (lo - pad)..(hi + pad))?;
    let names: Vec<String> = sizes.iter().map(|&l| labels_name(l)).collect();
    chart
        .configure_mesh()
        .x_labels(n + 1)
        .x_label_formatter(&|x| group_name(&names, *x))
        .light_line_style(RGBColor(238, 238, 238))
        .x_desc("labelled trajectories")
        .y_desc("score / dataset's best return (mean over datasets)")
        .label_style(("sans-serif", 15))
        .draw()?;
    for (i, line) in lines.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        // BC's one point spans the width: it needs no labels.
        let pts: Vec<(f64, &Stat)> = match line.method.labelled() {
            true => line.points.iter().map(|(l, s)| (pos(*l), s)).collect(),
            false => line
                .points
                .first()
                .map(|(_, s)| vec![(-0.2, s), (n as f64 - 0.8, s)])
                .unwrap_or_default(),
        };
        let upper = pts
            .iter()
            .map(|(x, s)| (*x, s.mean + s.ci95.unwrap_or(0.0)));
        let lower = pts
            .iter()
            .rev()
            .map(|(x, s)| (*x, s.mean - s.ci95.unwrap_or(0.0)));
        chart.draw_series(std::iter::once(Polygon::new(
            upper.chain(lower).collect::<Vec<_>>(),
            color.mix(0.15),
        )))?;
        let mean: Vec<(f64, f64)> = pts.iter().map(|(x, s)| (*x, s.mean)).collect();
        chart
            .draw_series(LineSeries::new(mean.clone(), color.stroke_width(2)))?
            .label(line.method.label())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        if line.method.labelled() {
            chart.draw_series(mean.iter().map(|&p| Circle::new(p, 4, color.filled())))?;
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .label_font(("sans-serif", 15))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()?;
    root.present()
}

/// The label size of the group at axis position `x` (groups sit at 0, 1, ...), blank between.
fn group_name(names: &[String], x: f64) -> String {
    let i = x.round();
    match (x - i).abs() < 1e-6 && i >= 0.0 {
        true => names.get(i as usize).cloned().unwrap_or_default(),
        false => String::new(),
    }
}

/// A job's learning curves from its `metrics.jsonl`: the training loss by step (the action MSE
/// of the transformer's runs, the TD loss of CQL's) and the protocol's evaluation by epoch.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Curves {
    pub loss_name: String,
    pub loss: Vec<(f64, f64)>,
    pub eval: Vec<(f64, f64)>,
}

impl Curves {
    /// Reads a run's metrics; lines it cannot read are skipped (a killed run's last line may be
    /// cut).
    pub fn read(metrics: &Path) -> Result<Curves> {
        let text = std::fs::read_to_string(metrics).map_err(|e| LabError::io(metrics, e))?;
        let mut c = Curves::default();
        for line in text.lines() {
            let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
                continue;
            };
            let step = v.get("step").and_then(|s| s.as_f64());
            if let (Some(e), Some(score)) = (
                v.get("epoch").and_then(|e| e.as_f64()),
                v.pointer("/eval/d4rl_normalized_mean")
                    .and_then(|s| s.as_f64()),
            ) {
                c.eval.push((e, score));
                continue;
            }
            for key in ["loss_action", "td_loss"] {
                if let (Some(s), Some(l)) = (step, v.get(key).and_then(|l| l.as_f64())) {
                    c.loss_name = key.into();
                    c.loss.push((s, l));
                    break;
                }
            }
        }
        Ok(c)
    }
}

/// Draws `DIR/JOB-ID.png` for every job of the plan that logged metrics; returns how many, and
/// the plateau rule's verdict on each one that logged evaluations ([`crate::plateau`]).
pub fn write_curves(plan: &Plan, dir: &Path) -> Result<(usize, Vec<crate::plateau::Row>)> {
    register_font();
    let (mut written, mut rows) = (0, Vec::new());
    for job in &plan.jobs {
        let metrics = plan.job_dir(job).join("metrics.jsonl");
        if !metrics.is_file() {
            continue;
        }
        let curves = Curves::read(&metrics)?;
        if curves.loss.is_empty() && curves.eval.is_empty() {
            continue;
        }
        if !curves.eval.is_empty() {
            // The plan's, not the log's: a run still going has logged steps past its last epoch.
            let steps_per_epoch = job.job.protocol().and_then(|p| p.epochs).map(|e| e.steps);
            rows.push(crate::plateau::Row {
                job: job.id.clone(),
                steps_per_epoch,
                plateau: crate::plateau::Plateau::of_curves(&curves),
            });
        }
        std::fs::create_dir_all(dir).map_err(|e| LabError::io(dir, e))?;
        let png = dir.join(format!("{}.png", job.id));
        let tmp = dir.join(format!("{}.partial.png", job.id));
        {
            let root = BitMapBackend::new(&tmp, (1000, 380)).into_drawing_area();
            draw_curves(root, &job.id, &curves).map_err(|e| LabError::io(&png, e))?;
        }
        std::fs::rename(&tmp, &png).map_err(|e| LabError::io(&png, e))?;
        written += 1;
    }
    Ok((written, rows))
}

fn draw_curves<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    c: &Curves,
) -> std::result::Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    root.fill(&WHITE)?;
    let root = root.titled(title, ("sans-serif", 18))?;
    let (left, right) = root.split_horizontally(500);
    let panels = [
        (
            left,
            &c.loss,
            "step",
            c.loss_name.as_str(),
            Palette99::pick(0),
        ),
        (
            right,
            &c.eval,
            "epoch",
            "evaluation (D4RL-normalized)",
            Palette99::pick(1),
        ),
    ];
    for (area, pts, x_desc, y_desc, color) in panels {
        if pts.is_empty() {
            continue;
        }
        let range = |f: fn(&(f64, f64)) -> f64| {
            let (lo, hi) = pts
                .iter()
                .map(f)
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
                    (a.min(x), b.max(x))
                });
            let pad = ((hi - lo) * 0.05).max(1e-6);
            (lo - pad)..(hi + pad)
        };
        let mut chart = ChartBuilder::on(&area)
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(range(|p| p.0), range(|p| p.1))?;
        chart
            .configure_mesh()
            .light_line_style(RGBColor(238, 238, 238))
            .x_desc(x_desc)
            .y_desc(y_desc)
            // Whole steps and epochs, few enough that 20,000 does not run into 24,000.
            .x_labels(6)
            .x_label_formatter(&|x| format!("{x:.0}"))
            .label_style(("sans-serif", 13))
            .draw()?;
        chart.draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))?;
        if x_desc == "epoch" {
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))?;
        }
    }
    root.present()
}

/// Draws Figure 3 (right), `map`'s cells over the maze `rows`, into `out` (`.png` or `.svg`):
/// darker is a better return-to-go, as in the paper; walls hatched grey; the goal ringed in red.
pub fn write_rtg_map(map: &RtgMap, rows: &[&str], out: &Path) -> Result<()> {
    register_font();
    let cell = 64u32;
    let (w, h) = (
        rows.iter().map(|r| r.len()).max().unwrap_or(1) as u32,
        rows.len() as u32,
    );
    let size = ((w * cell + 160).max(720), h * cell + 44 + 50);
    let ext = out.extension().and_then(|e| e.to_str()).unwrap_or("");
    let tmp = out.with_extension(format!("partial.{ext}"));
    let drawn = match ext {
        "png" => {
            let area = BitMapBackend::new(&tmp, size).into_drawing_area();
            draw_rtg_map(area, map, rows, cell).map_err(|e| LabError::io(out, e))
        }
        "svg" => {
            let area = SVGBackend::new(&tmp, size).into_drawing_area();
            draw_rtg_map(area, map, rows, cell).map_err(|e| LabError::io(out, e))
        }
        _ => {
            return Err(LabError::io(
                out,
                "the map is written as .png or .svg (name the file so)",
            ));
        }
    };
    // A map that failed to draw (a full disk) leaves no part of itself behind.
    let placed = drawn.and_then(|()| Ok(pdt_data::durable::place(&tmp, out)?));
    if placed.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    placed
}

fn draw_rtg_map<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    map: &RtgMap,
    rows: &[&str],
    cell: u32,
) -> std::result::Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    root.fill(&WHITE)?;
    let title = format!(
        "{}: the RTG head's best return-to-go (expected max of {} draws)",
        map.env, map.samples
    );
    root.draw(&Text::new(title, (20, 14), ("sans-serif", 16)))?;
    let (x0, y0) = (20i32, 44i32);
    let c = cell as i32;
    let (lo, hi) = map
        .cells
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x.best), b.max(x.best))
        });
    // Enough decimals to tell neighbouring cells apart.
    let digits = if hi - lo < 10.0 { 1 } else { 0 };
    let shade = |v: f64| {
        let t = match hi > lo {
            true => (v - lo) / (hi - lo),
            false => 0.5,
        };
        // Pale yellow (worst) to dark blue (best).
        let mix = |a: f64, b: f64| (a + (b - a) * t).round() as u8;
        RGBColor(mix(255.0, 8.0), mix(247.0, 48.0), mix(188.0, 107.0))
    };
    for (i, row) in rows.iter().enumerate() {
        for (j, tile) in row.bytes().enumerate() {
            let (x, y) = (x0 + j as i32 * c, y0 + i as i32 * c);
            if tile == b'#' {
                root.draw(&Rectangle::new(
                    [(x, y), (x + c, y + c)],
                    RGBColor(190, 190, 190).filled(),
                ))?;
                for k in (0..c).step_by(12) {
                    root.draw(&PathElement::new(
                        vec![(x + k, y + c), (x + c, y + k)],
                        RGBColor(160, 160, 160),
                    ))?;
                }
            }
        }
    }
    for cl in &map.cells {
        let (x, y) = (x0 + cl.col as i32 * c, y0 + cl.row as i32 * c);
        let fill = shade(cl.best);
        root.draw(&Rectangle::new([(x, y), (x + c, y + c)], fill.filled()))?;
        let ink = match (fill.0 as u32 + fill.1 as u32 + fill.2 as u32) < 380 {
            true => WHITE,
            false => BLACK,
        };
        root.draw(&Text::new(
            format!("{:.*}", digits, cl.best),
            (x + 8, y + c / 2 - 8),
            ("sans-serif", 15).into_font().color(&ink),
        ))?;
        if cl.goal {
            root.draw(&Circle::new(
                (x + c / 2, y + c / 2),
                c / 2 - 4,
                RED.stroke_width(3),
            ))?;
            root.draw(&Text::new(
                "goal",
                (x + 4, y + c - 18),
                ("sans-serif", 13).into_font().color(&RED),
            ))?;
        }
    }
    // The scale, best at the top.
    let grid_w = rows.iter().map(|r| r.len()).max().unwrap_or(1) as i32 * c;
    let (sx, steps) = (x0 + grid_w + 24, 10);
    let bar_h = (rows.len() as i32 * c).max(100);
    for k in 0..steps {
        let v = hi - (hi - lo) * k as f64 / (steps - 1) as f64;
        let y = y0 + bar_h * k / steps;
        root.draw(&Rectangle::new(
            [(sx, y), (sx + 24, y + bar_h / steps)],
            shade(v).filled(),
        ))?;
    }
    for (v, y) in [(hi, y0), (lo, y0 + bar_h - 14)] {
        root.draw(&Text::new(
            format!("{v:.digits$}"),
            (sx + 30, y),
            ("sans-serif", 14),
        ))?;
    }
    let rho = map.spearman.map_or("—".to_string(), |r| format!("{r:.2}"));
    root.draw(&Text::new(
        format!("Spearman rho (value vs nearness to the goal): {rho}"),
        (x0, y0 + rows.len() as i32 * c + 14),
        ("sans-serif", 15),
    ))?;
    root.present()
}
