//! maze2d: D4RL's point mass in a maze (`d4rl/pointmaze/maze_model.py`), with the MJCF written
//! by pdt from the maze layout. Semantics kept from D4RL, quirks included:
//! - coordinates are maze-cell indices (row, column): wall (i, j) is a box at (i + 1, j + 1) and
//!   the particle's body sits at (1.2, 1.2), so `qpos = (i, j)` puts it 0.2 off cell (i, j)'s
//!   wall grid, exactly as in D4RL;
//! - before each step the action is clipped to [-1, 1] and `qvel` to [-5, 5] (then `mj_forward`);
//! - frame skip 1 (dt 0.01), sparse reward 1 when `||qpos - goal|| <= 0.5`, never terminates;
//! - reset: a uniformly chosen free or goal cell + U(+-0.1), velocity 0.1 N(0, 1);
//! - episodes truncate at 300 (umaze), 600 (medium), 800 (large) steps.

use crate::error::Result;
use crate::sim::{Sim, load_model_str};
use crate::{Environment, ModelSource, Step};

/// D4RL's three evaluation mazes (`U_MAZE`, `MEDIUM_MAZE`, `LARGE_MAZE`); `G` is the goal.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MazeLayout {
    Umaze,
    Medium,
    Large,
}

impl MazeLayout {
    /// The maze of a maze2d env, `None` for every other env.
    pub fn of(id: pdt_data::EnvId) -> Option<MazeLayout> {
        [MazeLayout::Umaze, MazeLayout::Medium, MazeLayout::Large]
            .into_iter()
            .find(|l| l.id() == id)
    }

    /// The env family of this maze.
    pub fn id(self) -> pdt_data::EnvId {
        use pdt_data::EnvId;
        match self {
            MazeLayout::Umaze => EnvId::Maze2dUmaze,
            MazeLayout::Medium => EnvId::Maze2dMedium,
            MazeLayout::Large => EnvId::Maze2dLarge,
        }
    }

    pub fn rows(self) -> &'static [&'static str] {
        match self {
            MazeLayout::Umaze => &["#####", "#GOO#", "###O#", "#OOO#", "#####"],
            MazeLayout::Medium => &[
                "########", "#OO##OO#", "#OO#OOO#", "##OOO###", "#OO#OOO#", "#O#OO#O#", "#OOO#OG#",
                "########",
            ],
            MazeLayout::Large => &[
                "############",
                "#OOOO#OOOOO#",
                "#O##O#O#O#O#",
                "#OOOOOO#OOO#",
                "#O####O###O#",
                "#OO#O#OOOOO#",
                "##O#O#O#O###",
                "#OO#OOO#OGO#",
                "############",
            ],
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            MazeLayout::Umaze => "maze2d-umaze-v1",
            MazeLayout::Medium => "maze2d-medium-v1",
            MazeLayout::Large => "maze2d-large-v1",
        }
    }

    /// D4RL's time limit, as the dataset's env records it.
    pub fn max_episode_steps(self) -> usize {
        self.id().max_episode_steps()
    }

    /// Cells `(row, column)` holding `tile`, in row-major order (numpy's `np.where` order).
    pub fn cells(self, tile: u8) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for (i, row) in self.rows().iter().enumerate() {
            for (j, c) in row.bytes().enumerate() {
                if c == tile {
                    out.push((i, j));
                }
            }
        }
        out
    }

    /// The MJCF of D4RL's `point_maze(maze_str)`, for MuJoCo 3 (whose compiler no longer takes
    /// `coordinate="local"`, the only frame it supports).
    pub fn mjcf(self) -> String {
        let mut walls = String::new();
        for (i, j) in self.cells(b'#') {
            walls.push_str(&format!(
                "    <geom conaffinity=\"1\" type=\"box\" name=\"wall_{i}_{j}\" material=\"wall\" \
                 pos=\"{} {} 0\" size=\"0.5 0.5 0.2\"/>\n",
                i as f64 + 1.0,
                j as f64 + 1.0
            ));
        }
        format!(
            r#"<mujoco model="point_maze">
  <compiler inertiafromgeom="true" angle="radian"/>
  <option timestep="0.01" gravity="0 0 0" iterations="20" integrator="Euler"/>
  <default>
    <joint damping="1" limited="false"/>
    <geom friction=".5 .1 .1" density="1000" margin="0.002" condim="1" contype="2" conaffinity="1"/>
  </default>
  <asset>
    <material name="groundplane" rgba="0.2 0.3 0.4 1"/>
    <material name="wall" rgba=".7 .5 .3 1"/>
    <material name="target" rgba=".6 .3 .3 1"/>
  </asset>
  <worldbody>
    <geom name="ground" size="40 40 0.25" pos="0 0 -0.1" type="plane" contype="1" conaffinity="0" material="groundplane"/>
    <body name="particle" pos="1.2 1.2 0">
      <geom name="particle_geom" type="sphere" size="0.1" rgba="0.0 0.0 1.0 0.0" contype="1"/>
      <site name="particle_site" pos="0 0 0" size="0.2" rgba="0.3 0.6 0.3 1"/>
      <joint name="ball_x" type="slide" pos="0 0 0" axis="1 0 0"/>
      <joint name="ball_y" type="slide" pos="0 0 0" axis="0 1 0"/>
    </body>
    <site name="target_site" pos="0 0 0" size="0.2" material="target"/>
{walls}  </worldbody>
  <actuator>
    <motor joint="ball_x" ctrlrange="-1.0 1.0" ctrllimited="true" gear="100"/>
    <motor joint="ball_y" ctrlrange="-1.0 1.0" ctrllimited="true" gear="100"/>
  </actuator>
</mujoco>
"#
        )
    }
}

/// A maze2d environment.
pub struct Maze {
    layout: MazeLayout,
    sim: Sim,
    /// Free cells then the goal cell: where a reset may put the particle.
    starts: Vec<(usize, usize)>,
    goal: [f64; 2],
}

impl Maze {
    pub fn new(layout: MazeLayout) -> Result<Maze> {
        let model = load_model_str(layout.name(), &layout.mjcf())?;
        let goals = layout.cells(b'G');
        let mut starts = layout.cells(b'O');
        starts.extend(&goals);
        let goal = goals
            .first()
            .map_or([0.0, 0.0], |&(i, j)| [i as f64, j as f64]);
        Ok(Maze {
            layout,
            sim: Sim::new(model, layout.max_episode_steps()),
            starts,
            goal,
        })
    }

    /// The goal, in qpos coordinates.
    pub fn goal(&self) -> [f64; 2] {
        self.goal
    }

    /// Moves the goal (D4RL's `set_target`; dataset collection draws new goals).
    pub fn set_goal(&mut self, goal: [f64; 2]) {
        self.goal = goal;
    }

    /// Starts a new time limit without touching the physics (a goal change in a stream).
    pub fn restart_clock(&mut self) {
        self.sim.elapsed = 0;
        self.sim.done = false;
    }

    fn obs(&self) -> Vec<f64> {
        self.sim
            .data
            .qpos()
            .iter()
            .chain(self.sim.data.qvel())
            .copied()
            .collect()
    }
}

impl Environment for Maze {
    fn name(&self) -> String {
        self.layout.name().into()
    }

    fn obs_dim(&self) -> usize {
        4
    }

    fn act_dim(&self) -> usize {
        2
    }

    fn dt(&self) -> f64 {
        self.sim.timestep()
    }

    fn action_bounds(&self) -> (Vec<f64>, Vec<f64>) {
        self.sim.ctrl_range()
    }

    fn set_time_limit(&mut self, steps: Option<usize>) {
        self.sim.time_limit = steps;
    }

    /// The model with its goal marker where D4RL's `set_marker` draws it (the goal cell's
    /// centre); the simulated model keeps it at the origin, where it changes nothing.
    fn model_source(&self) -> ModelSource {
        let marker = format!(
            r#"<site name="target_site" pos="{} {} 0""#,
            self.goal[0] + 1.0,
            self.goal[1] + 1.0
        );
        ModelSource::Xml(
            self.layout
                .mjcf()
                .replace(r#"<site name="target_site" pos="0 0 0""#, &marker),
        )
    }

    fn max_episode_steps(&self) -> usize {
        self.layout.max_episode_steps()
    }

    fn reset(&mut self, seed: Option<u64>) -> Vec<f64> {
        use rand::RngExt;
        self.sim.begin(seed);
        let (i, j) = self.starts[self.sim.rng.random_range(0..self.starts.len())];
        let noise = self.sim.uniform(2, 0.1);
        let qpos = [i as f64 + noise[0], j as f64 + noise[1]];
        let qvel = self.sim.normal(2, 0.1);
        let _ = self.sim.set_state(self.layout.name(), &qpos, &qvel);
        self.obs()
    }

    fn step(&mut self, action: &[f32]) -> Result<Step> {
        let name = self.layout.name();
        self.sim.check_action(name, action)?;
        let action: Vec<f32> = action.iter().map(|a| a.clamp(-1.0, 1.0)).collect();
        let qpos = self.sim.data.qpos().to_vec();
        let qvel: Vec<f64> = self
            .sim
            .data
            .qvel()
            .iter()
            .map(|v| v.clamp(-5.0, 5.0))
            .collect();
        self.sim.set_state(name, &qpos, &qvel)?;
        // D4RL's gym never called mj_rnePostConstraint; it changes no state either way.
        self.sim.simulate(name, &action, 1, false)?;
        let obs = self.obs();
        let dist = ((obs[0] - self.goal[0]).powi(2) + (obs[1] - self.goal[1]).powi(2)).sqrt();
        let reward = if dist <= 0.5 { 1.0 } else { 0.0 };
        let truncated = self.sim.finish(false);
        Ok(Step {
            obs,
            reward,
            terminated: false,
            truncated,
        })
    }

    fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<Vec<f64>> {
        self.sim.set_state(self.layout.name(), qpos, qvel)?;
        Ok(self.obs())
    }

    fn qpos(&self) -> Vec<f64> {
        self.sim.data.qpos().to_vec()
    }

    fn qvel(&self) -> Vec<f64> {
        self.sim.data.qvel().to_vec()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_have_one_goal_and_walls_all_round() {
        for layout in [MazeLayout::Umaze, MazeLayout::Medium, MazeLayout::Large] {
            assert_eq!(layout.cells(b'G').len(), 1, "{layout:?}");
            let rows = layout.rows();
            assert!(rows[0].bytes().all(|c| c == b'#'));
            assert!(rows.iter().all(|r| r.len() == rows[0].len()));
        }
        assert_eq!(MazeLayout::Umaze.cells(b'G'), vec![(1, 1)]);
        assert_eq!(MazeLayout::Large.cells(b'G'), vec![(7, 9)]);
    }
}
