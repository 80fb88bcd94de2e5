//! The environments' contract beyond gymnasium conformance (tests/py/test_env_conformance.py):
//! seeded resets, bad actions, MuJoCo instability, maze2d rewards, time limits and info.

use pdt_env::{EnvError, make};

#[test]
fn the_same_seed_gives_the_same_episode_start() {
    for name in ["halfcheetah", "hopper-v5", "walker2d", "maze2d-medium"] {
        let mut a = make(name).unwrap();
        let mut b = make(name).unwrap();
        assert_eq!(a.reset(Some(5)), b.reset(Some(5)), "{name}");
        assert_ne!(
            a.reset(Some(5)),
            a.reset(Some(6)),
            "{name}: the seed must matter"
        );
        let obs = a.reset(None);
        assert_eq!(obs.len(), a.obs_dim());
    }
}

#[test]
fn wrong_length_and_nan_actions_are_refused_before_mujoco_sees_them() {
    let mut env = make("hopper").unwrap();
    env.reset(Some(0));
    let before = env.qpos();
    match env.step(&[0.0, 0.0]) {
        Err(EnvError::ActionLength {
            got: 2, want: 3, ..
        }) => {}
        other => panic!("{other:?}"),
    }
    match env.step(&[0.0, f32::NAN, 0.0]) {
        Err(EnvError::NonFiniteAction { index: 1, .. }) => {}
        other => panic!("{other:?}"),
    }
    assert_eq!(
        env.qpos(),
        before,
        "a refused action must not step the physics"
    );
    assert!(env.step(&[0.0, 0.0, 0.0]).is_ok());
}

#[test]
fn exploding_physics_fails_the_episode_instead_of_continuing() {
    let mut env = make("hopper").unwrap();
    env.reset(Some(0));
    let qpos = env.qpos();
    env.set_state(&qpos, &[1e12; 6]).unwrap();
    let err = env.step(&[0.0; 3]).unwrap_err();
    assert!(matches!(err, EnvError::Unstable { step: 1, .. }), "{err}");
    assert!(err.to_string().contains("unstable"), "{err}");
    assert!(matches!(
        env.step(&[0.0; 3]),
        Err(EnvError::EpisodeOver { .. })
    ));
    // A reset starts over cleanly.
    env.reset(Some(0));
    assert!(env.step(&[0.0; 3]).is_ok());
}

#[test]
fn locomotion_episodes_end_by_falling_and_v4_pays_the_falling_step() {
    // v4 and v5 Hopper share the XML, so the same actions give the same fall.
    let fall = |name: &str| {
        let mut env = make(name).unwrap();
        env.reset(Some(1));
        let mut steps = 0;
        loop {
            // Full torque one way topples the hopper long before the time limit.
            let s = env.step(&[1.0, -1.0, 1.0]).unwrap();
            steps += 1;
            if s.terminated || s.truncated {
                break (s, steps);
            }
        }
    };
    let (v4, n4) = fall("Hopper-v4");
    let (v5, n5) = fall("Hopper-v5");
    assert!(v4.terminated && !v4.truncated && n4 < 1000, "{n4}");
    assert_eq!((n4, &v4.obs), (n5, &v5.obs));
    // v4 still pays the healthy reward on the step that falls; v5 does not.
    assert_eq!(v4.reward - v5.reward, 1.0);
}

#[test]
fn maze2d_pays_one_within_half_a_cell_of_the_goal_and_truncates() {
    let mut env = make("maze2d-umaze-v1").unwrap();
    env.reset(Some(0));
    env.set_state(&[1.1, 1.0], &[0.0, 0.0]).unwrap();
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().reward, 1.0);
    env.set_state(&[3.0, 3.0], &[0.0, 0.0]).unwrap();
    assert_eq!(env.step(&[0.0, 0.0]).unwrap().reward, 0.0);

    env.reset(Some(0));
    let mut n = 0;
    loop {
        // Out-of-range actions are clipped, not refused (D4RL's maze2d clips them).
        let s = env.step(&[3.0, -3.0]).unwrap();
        n += 1;
        assert!(!s.terminated);
        assert!(s.obs[2].abs() <= 5.0 + 1.0 && s.obs[3].abs() <= 5.0 + 1.0);
        if s.truncated {
            break;
        }
    }
    assert_eq!(n, 300);
}

#[test]
fn unknown_envs_are_named_and_d4rl_names_find_their_env() {
    let e = make("ant").err().unwrap().to_string();
    assert!(
        e.contains("unknown env 'ant'") && e.contains("hopper"),
        "{e}"
    );
    // D4RL's kitchen names are FrankaKitchen-v1, in D4RL's 60-dim layout.
    let k = make("kitchen-partial-v0").unwrap();
    assert_eq!(
        (k.name(), k.obs_dim(), k.act_dim()),
        ("FrankaKitchen-v1".into(), 60, 9)
    );
}

/// The paper's kitchen pays its four tasks in their order (microwave, kettle, light switch,
/// slide cabinet); the reference's reward pays each task within reach.
#[test]
fn the_papers_kitchen_pays_its_tasks_in_order() {
    use pdt_env::kitchen::{TARGET_ORDER, TASKS};
    use pdt_env::{Environment, Kitchen, KitchenOptions};
    let at_goal = |q: &mut Vec<f64>, task: &str| {
        let (_, idx, goal) = TASKS.iter().find(|t| t.0 == task).copied().unwrap();
        for (&j, &g) in idx.iter().zip(goal) {
            q[j] = g;
        }
    };
    let still = [0.0f32; 9];
    for (opts, first, second) in [
        (KitchenOptions::paper(), 0.0, 2.0),
        (
            KitchenOptions {
                tasks_to_complete: TARGET_ORDER.iter().map(|t| t.to_string()).collect(),
                ..KitchenOptions::default()
            },
            1.0,
            1.0,
        ),
    ] {
        let mut k = Kitchen::new(opts).unwrap();
        k.reset(Some(0));
        // The kettle on its burner first: out of the order, the paper's reward waits.
        let mut q = k.qpos();
        at_goal(&mut q, "kettle");
        let v = vec![0.0; q.len() - 1];
        k.set_state(&q, &v).unwrap();
        assert_eq!(k.step(&still).unwrap().reward, first);
        // Then the microwave: the order's first two are done at once.
        let mut q = k.qpos();
        at_goal(&mut q, "microwave");
        k.set_state(&q, &vec![0.0; v.len()]).unwrap();
        assert_eq!(k.step(&still).unwrap().reward, second);
        assert_eq!(k.step(&still).unwrap().reward, 0.0);
    }
    // D4RL's kitchen names give the paper's: 60 = 9 + 21 + the four goals at their indices.
    let mut k = make("kitchen-partial-v0").unwrap();
    let obs = k.reset(Some(0));
    assert_eq!((obs[30 + 22], obs[30 + 19]), (-0.75, 0.37));
    assert_eq!(obs[30 + 11], 0.0, "the burners are not the paper's tasks");
}

#[test]
fn the_time_limit_is_the_envs_own_unless_a_wrapper_takes_it() {
    let mut env = make("halfcheetah-v5").unwrap();
    env.set_time_limit(Some(7));
    env.reset(Some(0));
    let flags: Vec<bool> = (0..7)
        .map(|_| env.step(&[0.0; 6]).unwrap().truncated)
        .collect();
    assert_eq!(flags, [false, false, false, false, false, false, true]);
    // Off, as under gymnasium's TimeLimit: past the registered 1000 steps without truncating.
    env.set_time_limit(None);
    env.reset(Some(0));
    assert!((0..1200).all(|_| !env.step(&[0.0; 6]).unwrap().truncated));
}

#[test]
fn info_carries_gymnasiums_keys() {
    let keys = |name: &str| {
        let mut env = make(name).unwrap();
        env.reset(Some(0));
        let reset: Vec<&str> = env.info().iter().map(|(k, _)| *k).collect();
        env.step(&vec![0.1; env.act_dim()]).unwrap();
        let step: Vec<&str> = env.info().iter().map(|(k, _)| *k).collect();
        (reset, step)
    };
    let (reset, step) = keys("HalfCheetah-v4");
    assert!(reset.is_empty());
    assert_eq!(
        step,
        ["x_position", "x_velocity", "reward_run", "reward_ctrl"]
    );
    let (reset, step) = keys("Hopper-v5");
    assert_eq!(reset, ["x_position", "z_distance_from_origin"]);
    assert_eq!(
        step,
        [
            "x_position",
            "z_distance_from_origin",
            "x_velocity",
            "reward_forward",
            "reward_ctrl",
            "reward_survive"
        ]
    );
    let mut env = make("Walker2d-v4").unwrap();
    env.reset(Some(0));
    env.step(&[0.5; 6]).unwrap();
    assert!(!env.info().iter().any(|(k, _)| *k == "reward_ctrl"));
    // The control cost as numpy computes it for a float32 action: w * sum(a^2) in float32.
    let cost = 1e-3f32 * (6.0 * 0.25);
    let mut v5 = make("Walker2d-v5").unwrap();
    v5.reset(Some(0));
    v5.step(&[0.5; 6]).unwrap();
    let ctrl = v5.info().into_iter().find(|(k, _)| *k == "reward_ctrl");
    assert_eq!(ctrl, Some(("reward_ctrl", pdt_env::InfoValue::F32(-cost))));
    assert!(make("maze2d-umaze").unwrap().info().is_empty());
}
