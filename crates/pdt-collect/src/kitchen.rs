//! FrankaKitchen data from a scripted controller (`pdt collect kitchen`, SPEC.md §11): D4RL's
//! kitchen demos were teleoperated and cannot be had, so pdt records its own.
//!
//! The controller acts only through the env's actions. It reads the state (as a teleoperator
//! sees the scene) and plans on a scratch copy of it ([`Kinematics`]):
//! - **Damped least squares** on the `end_effector` site: the position error (capped at a
//!   speed), the rotation error `0.5 sum(r_i x rd_i)` (capped too), `dq = J' (J J' + l^2 I)^-1 e`,
//!   joints that a step would push past their limits locked and the step solved again, and a
//!   null-space pull towards a nominal posture.
//! - **A reference that leads the joints.** The env's position servo targets the observed qpos
//!   plus the action's velocity, so under gravity and load a plain velocity command stalls a few
//!   centimetres short; the controller integrates its steps into a joint reference and commands
//!   the gap (at most [`LEAD`]), the integral action the servo lacks.
//! - **Per-task scripts**: doors (microwave, hinge cabinet) are grasped at the handle and pulled
//!   along their hinge's arc; the kettle is lifted by its handle, carried towards its burner and
//!   set down; the light switch and the slide cabinet are pushed with closed fingers; a burner
//!   knob is grasped and turned. Each starts with a joint-space move to an IK-solved pre-pose,
//!   through a random via-point.
//! - Gaussian action noise ([`KitchenCollect::action_noise`], a third of it in contact).
//!
//! Qualities, as D4RL's: `complete` does the paper's four target tasks in order; `mixed` does
//! four tasks drawn from all seven, never the targets in order; `partial` is a third
//! `complete` episodes and the rest `mixed`. Each episode ends when its plan is done or after
//! the env's 280 steps; rewards follow the labelling rule asked for ([`KitchenReward`]).
//! Measured at the default noise: `complete` did the four targets in order in 20 of 20 episodes
//! (225-257 steps); over pdt/kitchen-partial-v0's 616 episodes each task was done in 86% (hinge
//! cabinet) to 99.5% (kettle) of the episodes that planned it.

use std::collections::BTreeMap;

use nalgebra::{Matrix3, Matrix6, SMatrix, SVector, Vector3, Vector6};
use pdt_data::kitchen::{KitchenReward, Labeller, TARGET_ORDER, TASKS, target_tasks, within_reach};
use pdt_env::kitchen::{ARM, Kinematics};
use pdt_env::{EnvError, Environment, Kitchen, KitchenOptions};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::ars::Transition;
use crate::collect::{self, Quality, Recorded, Size};
use crate::error::Result;

/// The share of `partial`'s episodes that do the four target tasks in order.
pub const PARTIAL_TARGET_SHARE: f64 = 1.0 / 3.0;

/// How far the joint reference may lead the joints (rad): the servo's pull under load.
pub const LEAD: f64 = 0.15;

/// What to collect.
#[derive(Clone, Debug)]
pub struct KitchenCollect {
    /// Complete, partial or mixed.
    pub quality: Quality,
    pub size: Size,
    pub seed: u64,
    /// Standard deviation of the Gaussian noise on free moves' actions (a third in contact).
    pub action_noise: f64,
    pub reward: KitchenReward,
}

/// How often each task was done.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TaskRate {
    /// Episodes whose plan had the task.
    pub planned: usize,
    /// Episodes in which it was done (within [`pdt_data::kitchen::BONUS_THRESH`] at some step).
    pub completed: usize,
}

/// What `pdt collect kitchen` says of its episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KitchenStats {
    pub reward: KitchenReward,
    /// Episodes planned as the four target tasks in order.
    pub target_planned: usize,
    /// Episodes that did the four target tasks in order (within the episode).
    pub target_completed: usize,
    /// Per task, by gymnasium-robotics' names.
    pub tasks: BTreeMap<String, TaskRate>,
}

/// One recorded episode and what it did.
pub struct KitchenEpisode {
    pub transitions: Vec<Transition>,
    /// Indices into [`TASKS`].
    pub plan: Vec<usize>,
    pub completed: Vec<usize>,
    /// The target tasks done in order, as the paper's rule counts them.
    pub in_order: usize,
}

/// The episodes `req` asks for, in parallel, the same for any thread count.
pub fn episodes(req: &KitchenCollect, recorded: Recorded) -> Result<Vec<KitchenEpisode>> {
    use std::sync::Mutex;
    // `episodes_of` sizes and cuts transitions; what else each episode did is kept by index.
    let done = Mutex::new(BTreeMap::new());
    let eps = collect::episodes_of(
        req.size,
        |i| {
            let e = episode(req, i)?;
            let mut done = done.lock().unwrap_or_else(|p| p.into_inner());
            done.insert(i, (e.plan, e.completed, e.in_order));
            Ok(e.transitions)
        },
        recorded,
    )?;
    let mut done = done.into_inner().unwrap_or_else(|p| p.into_inner());
    Ok(eps
        .into_iter()
        .enumerate()
        .map(|(i, transitions)| {
            let (plan, completed, in_order) = done.remove(&(i as u64)).unwrap_or_default();
            KitchenEpisode {
                transitions,
                plan,
                completed,
                in_order,
            }
        })
        .collect())
}

/// Per-task rates over `episodes`.
pub fn stats(episodes: &[KitchenEpisode], reward: KitchenReward) -> KitchenStats {
    let target = target_tasks();
    let mut tasks: BTreeMap<String, TaskRate> = TASKS
        .iter()
        .map(|t| (t.0.to_string(), TaskRate::default()))
        .collect();
    for e in episodes {
        for &t in &e.plan {
            let rate = tasks.entry(TASKS[t].0.into()).or_default();
            rate.planned += 1;
            rate.completed += usize::from(e.completed.contains(&t));
        }
    }
    KitchenStats {
        reward,
        target_planned: episodes.iter().filter(|e| e.plan == target).count(),
        target_completed: episodes
            .iter()
            .filter(|e| e.in_order == TARGET_ORDER.len())
            .count(),
        tasks,
    }
}

/// Episode `i`'s plan: the targets in order, or four of the seven tasks that are not.
fn plan(quality: Quality, rng: &mut ChaCha8Rng) -> Vec<usize> {
    let target = target_tasks();
    let complete = match quality {
        Quality::Complete => true,
        Quality::Partial => rng.random_bool(PARTIAL_TARGET_SHARE),
        _ => false,
    };
    if complete {
        return target;
    }
    loop {
        let mut all: Vec<usize> = (0..TASKS.len()).collect();
        // A partial Fisher-Yates shuffle: the first four are a uniform ordered draw.
        for k in 0..target.len() {
            let j = rng.random_range(k..all.len());
            all.swap(k, j);
        }
        all.truncate(target.len());
        if all != target {
            return all;
        }
    }
}

/// One scripted episode.
pub fn episode(req: &KitchenCollect, i: u64) -> Result<KitchenEpisode> {
    let seed = req.seed.wrapping_mul(1_000_003).wrapping_add(i);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x4B17);
    let plan = plan(req.quality, &mut rng);
    let mut env = Kitchen::new(KitchenOptions {
        reward: Some(req.reward),
        ..KitchenOptions::paper()
    })?;
    let obs = env.reset(Some(seed));
    let kin = env.kinematics()?;
    let target = target_tasks();
    let mut script = Script {
        r0: to_matrix(kin.end_effector().rot),
        kin,
        rng,
        noise: req.action_noise,
        qref: None,
        obs,
        out: Vec::new(),
        completed: Vec::new(),
        order: Labeller::new(KitchenReward::Ordered, target),
        in_order: 0,
        env,
    };
    match plan.iter().find_map(|&t| script.task(t).err()) {
        Some(Halt::Env(e)) => return Err(e.into()),
        // The plan is done before the env's time limit: the episode ends there.
        None => {
            if let Some(last) = script.out.last_mut() {
                last.truncated = true;
            }
        }
        Some(Halt::Over) => {}
    }
    Ok(KitchenEpisode {
        transitions: script.out,
        plan,
        completed: script.completed,
        in_order: script.in_order,
    })
}

/// Why a script stops early.
enum Halt {
    /// The env's episode ended.
    Over,
    Env(EnvError),
}

type Go = std::result::Result<(), Halt>;

/// A Cartesian target for the end effector: a position, and a rotation unless it is free.
#[derive(Clone, Copy)]
struct Target {
    pos: Vector3<f64>,
    rot: Option<Matrix3<f64>>,
}

fn at(pos: Vector3<f64>, rot: Matrix3<f64>) -> Target {
    Target {
        pos,
        rot: Some(rot),
    }
}

fn free(pos: Vector3<f64>) -> Target {
    Target { pos, rot: None }
}

/// Hand open or closed (the fingers' action).
const OPEN: f64 = 1.0;
const CLOSED: f64 = -1.0;
/// Joint-space moves' speed (rad/s): the env's top speed is 2.
const JOINT_SPEED: f64 = 2.0;
/// The nominal posture the null space pulls towards.
const NOMINAL: [f64; ARM] = [0.0, -0.5, 0.0, -2.2, 0.0, 1.9, 0.8];
/// Half-width of the random via-point added to each pre-pose (m).
const VIA: f64 = 0.03;
/// The kettle is set down this far along its burner's way (its goal is y 0.75; 0.3 away
/// counts, and the arm reaches 0.56 without stretching).
const KETTLE_DROP: [f64; 2] = [-0.23, 0.56];

struct Script {
    env: Kitchen,
    kin: Kinematics,
    /// The hand's start orientation: pointing into the kitchen, fingers side by side.
    r0: Matrix3<f64>,
    rng: ChaCha8Rng,
    noise: f64,
    qref: Option<[f64; ARM]>,
    obs: Vec<f64>,
    out: Vec<Transition>,
    completed: Vec<usize>,
    order: Labeller,
    in_order: usize,
}

fn to_matrix(rot: [[f64; 3]; 3]) -> Matrix3<f64> {
    Matrix3::from_fn(|r, c| rot[r][c])
}

fn v3(p: [f64; 3]) -> Vector3<f64> {
    Vector3::from(p)
}

fn rot_z(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

fn rot_y(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

/// The hand pointing down, fingers closing along y; and the same turned half a turn.
fn top_down() -> [Matrix3<f64>; 2] {
    let down = Matrix3::new(-1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0);
    let flip = Matrix3::from_diagonal(&Vector3::new(-1.0, -1.0, 1.0));
    [down, down * flip]
}

/// The small-angle rotation taking `r` to `rd`, in world coordinates.
fn rotation_error(r: &Matrix3<f64>, rd: &Matrix3<f64>) -> Vector3<f64> {
    (0..3)
        .map(|i| r.column(i).cross(&rd.column(i)))
        .sum::<Vector3<f64>>()
        * 0.5
}

fn cap(v: &mut Vector3<f64>, max: f64) {
    let n = v.norm();
    if n > max {
        *v *= max / n;
    }
}

impl Script {
    fn arm_q(&self) -> [f64; ARM] {
        let q = self.env.qpos();
        std::array::from_fn(|j| q[j])
    }

    fn site(&self, name: &str) -> std::result::Result<Vector3<f64>, Halt> {
        self.kin.site(name).map(v3).map_err(Halt::Env)
    }

    /// One damped-least-squares step from `qpos` towards `target` at `speed` (m/s): the joint
    /// step and the position error before it.
    fn ik_step(
        &mut self,
        qpos: &[f64],
        target: &Target,
        speed: f64,
        nominal: bool,
    ) -> ([f64; ARM], f64) {
        const DAMPING: f64 = 0.05;
        const TURN: f64 = 2.0;
        const MARGIN: f64 = 0.02;
        let dt = self.env.dt();
        self.kin.set(qpos);
        let ee = self.kin.end_effector();
        let (p, r) = (v3(ee.pos), to_matrix(ee.rot));
        let j = self.kin.jacobian();
        let jac = SMatrix::<f64, 6, ARM>::from_fn(|row, c| j[row][c]);
        let mut dp = target.pos - p;
        let err = dp.norm();
        cap(&mut dp, speed * dt);
        let mut e = Vector6::zeros();
        e.fixed_rows_mut::<3>(0).copy_from(&dp);
        let mut w = Vector6::repeat(1.0);
        match target.rot {
            Some(rd) => {
                let mut dr = rotation_error(&r, &rd);
                cap(&mut dr, TURN * dt);
                e.fixed_rows_mut::<3>(3).copy_from(&dr);
            }
            None => w.fixed_rows_mut::<3>(3).fill(0.0),
        }
        let range = self.kin.arm_range();
        let q: SVector<f64, ARM> = SVector::from_fn(|j, _| qpos[j]);
        let mut unlocked = SVector::<f64, ARM>::repeat(1.0);
        let mut dq = SVector::<f64, ARM>::zeros();
        // Active set: a joint the step would push past its limit is locked, and the step solved
        // again without it.
        for _ in 0..4 {
            let jw = SMatrix::<f64, 6, ARM>::from_fn(|row, c| w[row] * jac[(row, c)] * unlocked[c]);
            let a: Matrix6<f64> = jw * jw.transpose() + Matrix6::identity() * DAMPING.powi(2);
            let Some(chol) = a.cholesky() else { break };
            dq = jw.transpose() * chol.solve(&w.component_mul(&e));
            if nominal {
                let null = SMatrix::<f64, ARM, ARM>::identity() - jw.transpose() * chol.solve(&jw);
                let pull = (SVector::from(NOMINAL) - q) * 0.05;
                dq += (null * pull).component_mul(&unlocked);
            }
            let mut locked = false;
            for j in 0..ARM {
                let (lo, hi) = (range[j][0] + MARGIN, range[j][1] - MARGIN);
                let past = (q[j] + dq[j] < lo && dq[j] < 0.0) || (q[j] + dq[j] > hi && dq[j] > 0.0);
                if unlocked[j] > 0.0 && past {
                    unlocked[j] = 0.0;
                    locked = true;
                }
            }
            if !locked {
                break;
            }
        }
        let step = std::array::from_fn(|j| {
            let (lo, hi) = (range[j][0] + MARGIN, range[j][1] - MARGIN);
            (q[j] + dq[j]).clamp(lo, hi) - q[j]
        });
        (step, err)
    }

    /// The joints that put the end effector at `target`, solved offline from the current ones.
    fn solve(&mut self, target: &Target) -> [f64; ARM] {
        let mut qpos = self.env.qpos();
        for _ in 0..300 {
            let (dq, _) = self.ik_step(&qpos, target, 0.5, true);
            for j in 0..ARM {
                qpos[j] += dq[j];
            }
        }
        std::array::from_fn(|j| qpos[j])
    }

    /// One env step: the joint reference advanced by `dq`, the gap to it commanded, noise
    /// (`scale` of the episode's) added; the transition recorded.
    fn act(&mut self, dq: [f64; ARM], grip: f64, scale: f64) -> Go {
        let q = self.arm_q();
        let dt = self.env.dt();
        let qref = self.qref.get_or_insert(q);
        let mut action = [0f32; 9];
        for j in 0..ARM {
            qref[j] = (qref[j] + dq[j]).clamp(q[j] - LEAD, q[j] + LEAD);
            // The env moves the target by action x 2 rad/s x dt.
            action[j] = ((qref[j] - q[j]) / (2.0 * dt)) as f32;
        }
        action[ARM] = grip as f32;
        action[ARM + 1] = grip as f32;
        for a in &mut action {
            let n: f64 = self.rng.sample(StandardNormal);
            *a = (f64::from(*a) + scale * self.noise * n).clamp(-1.0, 1.0) as f32;
        }
        let (qpos, qvel) = (self.env.qpos(), self.env.qvel());
        let step = self.env.step(&action).map_err(Halt::Env)?;
        let now = self.env.qpos();
        for t in 0..TASKS.len() {
            if !self.completed.contains(&t) && within_reach(t, |j| now[j]) {
                self.completed.push(t);
            }
        }
        self.in_order += self.order.reward(|t| within_reach(t, |j| now[j])) as usize;
        let obs = std::mem::replace(&mut self.obs, step.obs.clone());
        self.out.push(Transition {
            obs,
            qpos,
            qvel,
            action: action.to_vec(),
            reward: step.reward,
            next_obs: step.obs,
            terminated: step.terminated,
            truncated: step.truncated,
        });
        if step.terminated || step.truncated {
            return Err(Halt::Over);
        }
        Ok(())
    }

    fn ee(&mut self) -> (Vector3<f64>, Matrix3<f64>) {
        let q = self.env.qpos();
        self.kin.set(&q);
        let ee = self.kin.end_effector();
        (v3(ee.pos), to_matrix(ee.rot))
    }

    /// Towards `target` until within `tol` or `steps` steps.
    fn reach(&mut self, target: Target, grip: f64, tol: f64, steps: usize, speed: f64) -> Go {
        self.reach_noisy(target, grip, tol, steps, speed, 1.0 / 3.0)
    }

    fn reach_noisy(
        &mut self,
        target: Target,
        grip: f64,
        tol: f64,
        steps: usize,
        speed: f64,
        noise: f64,
    ) -> Go {
        for _ in 0..steps {
            let q = self.env.qpos();
            let (dq, err) = self.ik_step(&q, &target, speed, true);
            if err < tol {
                return Ok(());
            }
            self.act(dq, grip, noise)?;
        }
        Ok(())
    }

    /// Stays at `target` for `steps` steps with the hand `grip` (grasps and releases).
    fn hold(&mut self, target: Target, grip: f64, steps: usize) -> Go {
        for _ in 0..steps {
            let q = self.env.qpos();
            let (dq, _) = self.ik_step(&q, &target, 0.3, false);
            self.act(dq, grip, 1.0 / 3.0)?;
        }
        Ok(())
    }

    /// A joint-space move to `q`, at most 40 steps.
    fn joints(&mut self, q: [f64; ARM], grip: f64) -> Go {
        let dt = self.env.dt();
        for _ in 0..40 {
            let now = self.arm_q();
            let e: [f64; ARM] = std::array::from_fn(|j| q[j] - now[j]);
            let max = e.iter().fold(0.0f64, |m, x| m.max(x.abs()));
            if max < 0.05 {
                return Ok(());
            }
            let scale = (JOINT_SPEED * dt / max).min(1.0);
            self.act(e.map(|x| x * scale), grip, 1.0)?;
        }
        Ok(())
    }

    /// The joint move to a pre-pose near `pos` (through a random via-point) for whichever of
    /// the hand orientations `rots` is nearest the current joints.
    fn pre_pose(&mut self, pos: Vector3<f64>, rots: &[Matrix3<f64>], grip: f64) -> Go {
        let via = Vector3::from_fn(|_, _| self.rng.random_range(-VIA..VIA));
        let now = self.arm_q();
        let far = |q: &[f64; ARM]| (0..ARM).fold(0.0f64, |m, j| m.max((q[j] - now[j]).abs()));
        let mut best: Option<[f64; ARM]> = None;
        for &rot in rots {
            let q = self.solve(&at(pos + via, rot));
            if best.is_none_or(|b| far(&q) < far(&b)) {
                best = Some(q);
            }
        }
        match best {
            Some(q) => self.joints(q, grip),
            None => Ok(()),
        }
    }

    fn task(&mut self, t: usize) -> Go {
        match TASKS[t].0 {
            "microwave" => self.door(
                "microwave",
                "microhandle_site",
                22,
                -1.0,
                0.55,
                1.0,
                0.08,
                0.25,
            ),
            "hinge cabinet" => self.door(
                "right_hinge_cabinet",
                "hinge_site2",
                21,
                1.0,
                1.3,
                0.5,
                -0.10,
                0.3,
            ),
            "kettle" => self.kettle(),
            "light switch" => self.push("light_site", [0.06, -0.005, 0.0], [-0.10, -0.02, 0.0]),
            "slide cabinet" => self.push("slide_site", [-0.08, 0.0, 0.0], [0.18, 0.0, 0.0]),
            "bottom burner" => self.knob("knob2_site", 11),
            "top burner" => self.knob("knob4_site", 15),
            _ => Ok(()),
        }
    }

    /// Grasps a door's vertical handle (`dz` above its site) and pulls it along the hinge's arc
    /// (`sign` the opening direction of qpos `qi`) until past `stop`; the hand turns with the
    /// door by `turn` of its angle.
    #[allow(clippy::too_many_arguments)]
    fn door(
        &mut self,
        joint: &str,
        site: &str,
        qi: usize,
        sign: f64,
        stop: f64,
        turn: f64,
        dz: f64,
        speed: f64,
    ) -> Go {
        let anchor = v3(self.kin.joint_anchor(joint).map_err(Halt::Env)?);
        let h0 = self.site(site)? + Vector3::new(0.0, 0.0, dz);
        let angle = |s: &Script| s.env.qpos()[qi];
        let th0 = angle(self);
        let rel = h0 - anchor;
        let radius = rel.xy().norm();
        let a0 = rel.y.atan2(rel.x) - th0;
        let arc = |th: f64| {
            Vector3::new(
                anchor.x + radius * (a0 + th).cos(),
                anchor.y + radius * (a0 + th).sin(),
                h0.z,
            )
        };
        let r0 = self.r0;
        let hand = |th: f64| rot_z(turn * th) * r0;
        let into = |th: f64| rot_z(turn * th) * Vector3::new(0.0, 1.0, 0.0);
        let th = angle(self);
        self.pre_pose(arc(th) - 0.10 * into(th), &[hand(th)], OPEN)?;
        self.reach(at(arc(th), hand(th)), OPEN, 0.02, 25, 0.4)?;
        self.hold(at(arc(th), hand(th)), CLOSED, 4)?;
        for _ in 0..40 {
            let th = angle(self);
            if sign * th > stop {
                break;
            }
            let next = th + sign * 0.12;
            let q = self.env.qpos();
            let (dq, _) = self.ik_step(&q, &at(arc(next), hand(next)), speed, true);
            self.act(dq, CLOSED, 1.0 / 3.0)?;
        }
        self.release_and_back(-0.10 * into(angle(self)) + Vector3::new(0.0, 0.0, 0.03))
    }

    /// Opens the hand where it is, then backs off by `by`.
    fn release_and_back(&mut self, by: Vector3<f64>) -> Go {
        let (p, _) = self.ee();
        self.hold(free(p), OPEN, 3)?;
        self.reach_noisy(free(p + by), OPEN, 0.03, 10, 0.6, 1.0)
    }

    /// Lifts the kettle by its handle from above, carries it towards its burner, sets it down.
    fn kettle(&mut self) -> Go {
        let k = self.site("kettle_site")?;
        let jitter = Vector3::new(
            0.01 * self.rng.sample::<f64, _>(StandardNormal),
            0.01 * self.rng.sample::<f64, _>(StandardNormal),
            0.0,
        );
        let drop = Vector3::new(KETTLE_DROP[0], KETTLE_DROP[1], k.z) + jitter;
        self.pre_pose(k + Vector3::new(0.0, 0.0, 0.15), &top_down(), OPEN)?;
        let k = self.site("kettle_site")?;
        let up = |h: f64| Vector3::new(0.0, 0.0, h);
        let hand = self.hand_down();
        self.reach(at(k + up(0.06), hand), OPEN, 0.02, 15, 0.5)?;
        self.reach(at(k + up(-0.01), hand), OPEN, 0.01, 25, 0.3)?;
        self.hold(at(k + up(-0.01), hand), CLOSED, 5)?;
        self.reach(at(k + up(0.08), hand), CLOSED, 0.02, 20, 0.3)?;
        self.reach(at(drop + up(0.08), hand), CLOSED, 0.03, 40, 0.5)?;
        self.reach(at(drop + up(0.005), hand), CLOSED, 0.02, 12, 0.4)?;
        self.hold(at(drop + up(0.005), hand), OPEN, 4)?;
        self.reach(at(drop + up(0.12), hand), OPEN, 0.03, 8, 0.6)
    }

    /// The top-down orientation nearest the hand's.
    fn hand_down(&mut self) -> Matrix3<f64> {
        let (_, r) = self.ee();
        let [down, flipped] = top_down();
        if r[(1, 1)] > 0.0 { down } else { flipped }
    }

    /// Pushes a lever or handle with closed fingers, from `start` to `end` (offsets from its
    /// site), having come in from the front.
    fn push(&mut self, site: &str, start: [f64; 3], end: [f64; 3]) -> Go {
        let s = self.site(site)?;
        let (start, end) = (s + v3(start), s + v3(end));
        let back = |d: f64| Vector3::new(0.0, -d, 0.0);
        let r0 = self.r0;
        self.pre_pose(start + back(0.12), &[r0], CLOSED)?;
        self.reach(at(start + back(0.06), r0), CLOSED, 0.015, 12, 0.5)?;
        let jitter = Vector3::from_fn(|_, _| self.rng.random_range(-0.003..0.003));
        self.reach(at(start + jitter, r0), CLOSED, 0.01, 15, 0.25)?;
        self.reach(at(end, r0), CLOSED, 0.015, 35, 0.3)?;
        let (p, _) = self.ee();
        self.reach_noisy(at(p + back(0.10), r0), CLOSED, 0.03, 10, 0.5, 1.0)
    }

    /// Grasps a burner knob from the front and turns it (the hand about its pointing axis)
    /// until qpos `qi` is past -0.75 (the goal is -0.88 or -0.92).
    fn knob(&mut self, site: &str, qi: usize) -> Go {
        let s = self.site(site)?;
        let r0 = self.r0;
        let back = |d: f64| Vector3::new(0.0, -d, 0.0);
        self.pre_pose(s + back(0.12), &[r0], OPEN)?;
        self.reach(at(s + back(0.06), r0), OPEN, 0.015, 12, 0.5)?;
        self.reach(at(s, r0), OPEN, 0.01, 15, 0.25)?;
        self.hold(at(s, r0), CLOSED, 4)?;
        for k in 0..25 {
            let turn = (0.1 * (k + 1) as f64).min(1.2);
            let q = self.env.qpos();
            let (dq, _) = self.ik_step(&q, &at(s, rot_y(turn) * r0), 0.3, false);
            self.act(dq, CLOSED, 1.0 / 3.0)?;
            if self.env.qpos()[qi] < -0.75 {
                break;
            }
        }
        self.release_and_back(back(0.10))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn req(quality: Quality, episodes: usize) -> KitchenCollect {
        KitchenCollect {
            quality,
            size: Size::Episodes(episodes),
            seed: 0,
            action_noise: 0.1,
            reward: KitchenReward::Ordered,
        }
    }

    #[test]
    fn the_script_chains_the_four_target_tasks_in_order_within_280_steps() {
        let r = req(Quality::Complete, 4);
        let eps = episodes(&r, &|_| {}).unwrap();
        let s = stats(&eps, r.reward);
        assert_eq!(s.target_planned, 4);
        assert!(s.target_completed >= 3, "{s:?}");
        for e in &eps {
            assert!(e.transitions.len() <= 280);
            let ret: f64 = e.transitions.iter().map(|t| t.reward).sum();
            // The ordered rule pays one per target task done in order.
            assert_eq!(ret, e.in_order as f64);
            // All four done ends the paper's env; a plan done short of it is cut there.
            let last = e.transitions.last().unwrap();
            assert_eq!(last.terminated, e.in_order == 4);
            assert!(last.terminated || last.truncated);
        }
    }

    #[test]
    fn mixed_plans_never_are_the_targets_in_order_and_partial_mixes_both() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let target = target_tasks();
        let mut targets = 0;
        for _ in 0..300 {
            let p = plan(Quality::Mixed, &mut rng);
            assert_eq!(p.len(), 4);
            assert_ne!(p, target);
            let mut sorted = p.clone();
            sorted.sort();
            sorted.dedup();
            assert_eq!(sorted.len(), 4, "{p:?}");
            targets += usize::from(plan(Quality::Partial, &mut rng) == target);
        }
        assert!((70..130).contains(&targets), "{targets} of 300");
    }
}
