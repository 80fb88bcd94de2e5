//! FrankaKitchen's tasks as data: which qpos entries each task reads and its goal
//! (gymnasium-robotics' `kitchen_env.py`, D4RL's the same), and the reward labels a kitchen
//! dataset can carry (SPEC.md §11). pdt-env's kitchen steps the same table.
//!
//! D4RL's 60-dim observation starts with the noisy qpos (robot 9, objects 21), so a task's
//! state is read at its qpos indices; the labels are computed from the state each step led to
//! (`next_observations`, else the trajectory's next observation; the last step of a trajectory
//! without either keeps its own).

use serde::{Deserialize, Serialize};

use crate::shard::Span;

/// The tasks: name, qpos indices, goal.
pub const TASKS: [(&str, &[usize], &[f64]); 7] = [
    ("bottom burner", &[11, 12], &[-0.88, -0.01]),
    ("top burner", &[15, 16], &[-0.92, -0.01]),
    ("light switch", &[17, 18], &[-0.69, -0.05]),
    ("slide cabinet", &[19], &[0.37]),
    ("hinge cabinet", &[20, 21], &[0.0, 1.45]),
    ("microwave", &[22], &[-0.75]),
    (
        "kettle",
        &[23, 24, 25, 26, 27, 28, 29],
        &[-0.23, 0.75, 1.62, 0.99, 0.0, 0.0, -0.06],
    ),
];

/// A task is done within this L2 distance of its goal (`BONUS_THRESH`).
pub const BONUS_THRESH: f64 = 0.3;

/// The paper's target tasks, in its order (kitchen-partial's goal).
pub const TARGET_ORDER: [&str; 4] = ["microwave", "kettle", "light switch", "slide cabinet"];

/// How a kitchen dataset's rewards are labelled.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum KitchenReward {
    /// The paper's: +1 when the next target task in [`TARGET_ORDER`] completes.
    #[default]
    Ordered,
    /// D4RL's: +1 the first time each target task completes, in any order.
    Once,
    /// Minari's: each step, how many target tasks are complete.
    Count,
}

impl KitchenReward {
    pub fn name(self) -> &'static str {
        match self {
            KitchenReward::Ordered => "ordered",
            KitchenReward::Once => "once",
            KitchenReward::Count => "count",
        }
    }
}

impl std::str::FromStr for KitchenReward {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "ordered" => Ok(KitchenReward::Ordered),
            "once" => Ok(KitchenReward::Once),
            "count" => Ok(KitchenReward::Count),
            _ => Err(format!(
                "{s:?} is not a kitchen reward (ordered, once, count)"
            )),
        }
    }
}

/// The task called `name`'s qpos indices and goal.
pub fn task(name: &str) -> Option<(&'static [usize], &'static [f64])> {
    TASKS.iter().find(|t| t.0 == name).map(|t| (t.1, t.2))
}

/// Whether the task `task` (an index into [`TASKS`]) is within [`BONUS_THRESH`] of its goal,
/// `qpos(j)` giving qpos entry `j`: the env's own, or a 60-dim observation's head.
pub fn within_reach(task: usize, qpos: impl Fn(usize) -> f64) -> bool {
    let (_, idx, goal) = TASKS[task];
    let d2: f64 = idx
        .iter()
        .zip(goal)
        .map(|(&j, g)| (qpos(j) - g).powi(2))
        .sum();
    d2.sqrt() < BONUS_THRESH
}

/// [`TARGET_ORDER`] as indices into [`TASKS`].
pub fn target_tasks() -> Vec<usize> {
    TARGET_ORDER
        .iter()
        .filter_map(|name| TASKS.iter().position(|t| t.0 == *name))
        .collect()
}

/// One episode's rewards under a rule, step by step, over its tasks (indices into [`TASKS`])
/// in their order: what a dataset's labels and the paper's env both count.
#[derive(Clone, Debug)]
pub struct Labeller {
    rule: KitchenReward,
    tasks: Vec<usize>,
    paid: Vec<bool>,
    /// How many of `tasks`, in order, the ordered rule has paid.
    next: usize,
}

impl Labeller {
    pub fn new(rule: KitchenReward, tasks: Vec<usize>) -> Labeller {
        Labeller {
            rule,
            paid: vec![false; tasks.len()],
            tasks,
            next: 0,
        }
    }

    /// A new episode.
    pub fn reset(&mut self) {
        self.paid.iter_mut().for_each(|p| *p = false);
        self.next = 0;
    }

    /// This step's reward; `done(task)` says whether a task stands in the state it led to.
    pub fn reward(&mut self, done: impl Fn(usize) -> bool) -> f64 {
        match self.rule {
            KitchenReward::Count => self.tasks.iter().filter(|&&t| done(t)).count() as f64,
            KitchenReward::Once => {
                let mut r = 0.0;
                for (&t, p) in self.tasks.iter().zip(self.paid.iter_mut()) {
                    if !*p && done(t) {
                        *p = true;
                        r += 1.0;
                    }
                }
                r
            }
            KitchenReward::Ordered => {
                // One step may finish several tasks of the order at once.
                let before = self.next;
                while self.next < self.tasks.len() && done(self.tasks[self.next]) {
                    self.next += 1;
                }
                (self.next - before) as f64
            }
        }
    }
}

/// Each step's reward under `rule` over the target tasks, from the states the steps led to.
/// `observations` (and `next_observations`, when the file has them) are `[n, obs_dim]`;
/// `spans` the trajectories.
pub fn relabel(
    observations: &[f32],
    next_observations: Option<&[f32]>,
    obs_dim: usize,
    spans: &[Span],
    rule: KitchenReward,
) -> Vec<f32> {
    let n = observations.len() / obs_dim.max(1);
    let mut rewards = vec![0.0f32; n];
    fn row(v: &[f32], t: usize, dim: usize) -> &[f32] {
        &v[t * dim..(t + 1) * dim]
    }
    let mut labels = Labeller::new(rule, target_tasks());
    for s in spans {
        let range = s.range();
        labels.reset();
        for t in range.clone() {
            let after = match next_observations {
                Some(next) => row(next, t, obs_dim),
                None if t + 1 < range.end => row(observations, t + 1, obs_dim),
                None => row(observations, t, obs_dim),
            };
            rewards[t] = labels.reward(|task| within_reach(task, |j| f64::from(after[j]))) as f32;
        }
    }
    rewards
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::split_trajectories;

    /// A 60-dim observation with the given target tasks at their goals.
    fn obs_with(tasks: &[&str]) -> Vec<f32> {
        let mut o = vec![0.0f32; 60];
        for name in tasks {
            let (idx, goal) = task(name).unwrap();
            for (&j, &g) in idx.iter().zip(goal) {
                o[j] = g as f32;
            }
        }
        o
    }

    #[test]
    fn each_rule_labels_the_states_the_steps_led_to() {
        // One trajectory: nothing, the kettle (out of order), the microwave (so kettle and
        // microwave both stand), then all four; no next_observations.
        let states = [
            obs_with(&[]),
            obs_with(&["kettle"]),
            obs_with(&["kettle", "microwave"]),
            obs_with(&TARGET_ORDER),
            obs_with(&TARGET_ORDER),
        ];
        let obs: Vec<f32> = states.concat();
        let spans = split_trajectories(&[false, false, false, false, true], &[false; 5]);
        let r = |rule| relabel(&obs, None, 60, &spans, rule);
        // Step t is scored on state t + 1; the last step on its own state.
        assert_eq!(r(KitchenReward::Count), vec![1.0, 2.0, 4.0, 4.0, 4.0]);
        assert_eq!(r(KitchenReward::Once), vec![1.0, 1.0, 2.0, 0.0, 0.0]);
        // The order: the kettle pays only once the microwave is done (both at step 1), then
        // light switch and slide cabinet together.
        assert_eq!(r(KitchenReward::Ordered), vec![0.0, 2.0, 2.0, 0.0, 0.0]);
        // next_observations, when the file has them, are what each step led to.
        let next: Vec<f32> = [&states[1..], &states[4..]].concat().concat();
        assert_eq!(
            relabel(&obs, Some(&next), 60, &spans, KitchenReward::Count)[4],
            4.0
        );
    }

    #[test]
    fn the_labels_restart_with_each_trajectory() {
        let obs: Vec<f32> = [
            obs_with(&[]),
            obs_with(&["microwave"]),
            obs_with(&[]),
            obs_with(&["microwave"]),
        ]
        .concat();
        let spans = split_trajectories(&[false, true, false, true], &[false; 4]);
        assert_eq!(
            relabel(&obs, None, 60, &spans, KitchenReward::Ordered),
            vec![1.0, 0.0, 1.0, 0.0]
        );
        assert_eq!("count".parse::<KitchenReward>(), Ok(KitchenReward::Count));
        assert!(
            "sum"
                .parse::<KitchenReward>()
                .unwrap_err()
                .contains("ordered")
        );
    }
}
