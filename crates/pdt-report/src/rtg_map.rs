//! Figure 3 (right): the RTG head's best return-to-go from each free cell of a maze.
//!
//! For every free cell `(i, j)` the fine-tuned model sees one first step, the particle at rest
//! in the cell (`qpos = (i, j)`, `qvel = 0`), and its RTG head gives a distribution over return
//! bins. A cell's value is what PDT's policy would pick there, in expectation: the expected
//! largest of `samples` draws (paper Eq. 3), computed exactly from the distribution instead of
//! sampled. The paper's claim is that cells nearer the goal get better returns-to-go;
//! [`RtgMap::spearman`] measures it as the rank correlation between a cell's value and its
//! (negated) walking distance to the goal.

use std::collections::VecDeque;
use std::path::Path;

use pdt_env::MazeLayout;
use pdt_eval::Policy;
use serde::Serialize;

use pdt_lab::error::Result;

/// One free cell of the maze.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RtgCell {
    pub row: usize,
    pub col: usize,
    /// The expected largest of `samples` return-to-go draws (return units).
    pub best: f64,
    /// The distribution's mean (return units).
    pub mean: f64,
    /// Cells to walk to the goal (4-neighbour moves through free cells).
    pub steps_to_goal: Option<usize>,
    pub goal: bool,
}

/// The map, with what it says about the paper's claim.
#[derive(Clone, Debug, Serialize)]
pub struct RtgMap {
    pub env: String,
    pub goal: (usize, usize),
    pub samples: usize,
    pub cells: Vec<RtgCell>,
    /// Spearman's rank correlation between `best` and minus `steps_to_goal` (1: strictly better
    /// nearer the goal); `None` when fewer than three cells reach the goal or the values tie.
    pub spearman: Option<f64>,
}

impl RtgMap {
    /// Queries `policy`'s RTG head at every free and goal cell of `layout`.
    pub fn of(policy: &Policy, layout: MazeLayout, samples: usize, path: &Path) -> Result<RtgMap> {
        let goal = layout.cells(b'G').first().copied().unwrap_or((0, 0));
        let mut cells = layout.cells(b'O');
        cells.extend(layout.cells(b'G'));
        cells.sort();
        let observations: Vec<Vec<f64>> = cells
            .iter()
            .map(|&(i, j)| vec![i as f64, j as f64, 0.0, 0.0])
            .collect();
        let (probs, centres) = policy.first_step_rtg(&observations, path)?;
        let steps = walking_distance(layout.rows(), goal);
        let cells: Vec<RtgCell> = cells
            .iter()
            .zip(&probs)
            .map(|(&(row, col), p)| RtgCell {
                row,
                col,
                best: expected_max(p, &centres, samples.max(1)),
                mean: p.iter().zip(&centres).map(|(p, c)| p * c).sum(),
                steps_to_goal: steps[row][col],
                goal: (row, col) == goal,
            })
            .collect();
        let (values, nearness): (Vec<f64>, Vec<f64>) = cells
            .iter()
            .filter_map(|c| c.steps_to_goal.map(|d| (c.best, -(d as f64))))
            .unzip();
        Ok(RtgMap {
            env: layout.name().into(),
            goal,
            samples,
            spearman: spearman(&values, &nearness),
            cells,
        })
    }
}

/// E[max of `n` draws] from a categorical distribution over ascending `values`:
/// sum over bins of value x (P(max <= bin) - P(max <= bin below)), P(max <= b) = F(b)^n.
pub fn expected_max(p: &[f64], values: &[f64], n: usize) -> f64 {
    let mut below = 0.0f64;
    let mut cdf = 0.0f64;
    let mut e = 0.0;
    for (pi, v) in p.iter().zip(values) {
        cdf = (cdf + pi).min(1.0);
        let at = cdf.powi(n as i32);
        e += v * (at - below);
        below = at;
    }
    e
}

/// Cells from `goal` through free cells (anything but `#`), 4-neighbour moves.
fn walking_distance(rows: &[&str], goal: (usize, usize)) -> Vec<Vec<Option<usize>>> {
    let grid: Vec<&[u8]> = rows.iter().map(|r| r.as_bytes()).collect();
    let mut dist: Vec<Vec<Option<usize>>> = grid.iter().map(|r| vec![None; r.len()]).collect();
    let mut queue = VecDeque::from([goal]);
    dist[goal.0][goal.1] = Some(0);
    while let Some((i, j)) = queue.pop_front() {
        let d = dist[i][j].unwrap_or(0);
        let next = [
            (i.wrapping_sub(1), j),
            (i + 1, j),
            (i, j.wrapping_sub(1)),
            (i, j + 1),
        ];
        for (a, b) in next {
            let free = grid
                .get(a)
                .and_then(|r| r.get(b))
                .is_some_and(|&c| c != b'#');
            if free && dist[a][b].is_none() {
                dist[a][b] = Some(d + 1);
                queue.push_back((a, b));
            }
        }
    }
    dist
}

/// Spearman's rho: Pearson's correlation of the ranks (ties take their mean rank).
pub fn spearman(x: &[f64], y: &[f64]) -> Option<f64> {
    if x.len() != y.len() || x.len() < 3 {
        return None;
    }
    let (rx, ry) = (ranks(x), ranks(y));
    let n = x.len() as f64;
    let (mx, my) = (rx.iter().sum::<f64>() / n, ry.iter().sum::<f64>() / n);
    let cov: f64 = rx.iter().zip(&ry).map(|(a, b)| (a - mx) * (b - my)).sum();
    let vx: f64 = rx.iter().map(|a| (a - mx).powi(2)).sum();
    let vy: f64 = ry.iter().map(|b| (b - my).powi(2)).sum();
    (vx > 0.0 && vy > 0.0).then(|| cov / (vx * vy).sqrt())
}

fn ranks(v: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut r = vec![0.0; v.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && v[order[j + 1]] == v[order[i]] {
            j += 1;
        }
        let mean = (i + j) as f64 / 2.0 + 1.0;
        for &k in &order[i..=j] {
            r[k] = mean;
        }
        i = j + 1;
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_expected_maximum_is_exact() {
        let values = [0.0, 1.0];
        // One draw: the mean. Two fair draws: the max is 1 unless both are 0.
        assert!((expected_max(&[0.5, 0.5], &values, 1) - 0.5).abs() < 1e-12);
        assert!((expected_max(&[0.5, 0.5], &values, 2) - 0.75).abs() < 1e-12);
        assert_eq!(expected_max(&[0.0, 1.0], &values, 10), 1.0);
    }

    #[test]
    fn distances_walk_around_walls() {
        let d = walking_distance(&["#####", "#GOO#", "###O#", "#OOO#", "#####"], (1, 1));
        assert_eq!(d[1][3], Some(2));
        // Around the U: down the right arm and back along the bottom.
        assert_eq!(d[3][1], Some(6));
        assert_eq!(d[2][1], None);
    }

    #[test]
    fn spearman_ranks_with_ties() {
        assert_eq!(spearman(&[1.0, 2.0, 3.0], &[10.0, 20.0, 30.0]), Some(1.0));
        assert_eq!(spearman(&[3.0, 2.0, 1.0], &[10.0, 20.0, 30.0]), Some(-1.0));
        assert_eq!(spearman(&[1.0, 1.0, 1.0], &[1.0, 2.0, 3.0]), None);
        let r = spearman(&[1.0, 1.0, 2.0, 3.0], &[1.0, 2.0, 3.0, 4.0]).expect("rho");
        assert!(r > 0.9 && r < 1.0, "{r}");
    }
}
