//! The batched, cached rollout against the plain one-episode, two-full-forwards loop, on real
//! MuJoCo with a randomly initialised model (what is compared is the machinery, not skill).

use std::path::Path;

use burn::prelude::*;
use pdt_data::EnvId;
use pdt_env::{EnvName, Version};
use pdt_eval::{EvalOptions, Mode, Policy, rollout_reference};
use pdt_model::{Artifact, ConfigView, DatasetIdentity, Kind, TokenOrder, weights_bytes};

fn checkpoint(kind: Kind, env: EnvId, obs: usize, act: usize) -> Artifact {
    checkpoint_in(kind, env, obs, act, None)
}

fn checkpoint_in(
    kind: Kind,
    env: EnvId,
    obs: usize,
    act: usize,
    order: Option<TokenOrder>,
) -> Artifact {
    let mut cfg = ConfigView::default();
    cfg.model.token_order = order;
    cfg.model.context = 4;
    cfg.model.embed_dim = 16;
    cfg.model.n_layer = 2;
    cfg.model.n_head = 2;
    cfg.model.rtg_bins = 8;
    let mut ckpt = Artifact::fresh(
        kind,
        cfg,
        DatasetIdentity {
            env: env.name().into(),
            source_sha256: "test".into(),
            n_trajectories: 1,
            n_transitions: 1,
            labelled: None,
            best_return: Some(300.0),
            labelled_best_return: Some(250.0),
            kitchen_reward: None,
        },
    );
    ckpt.state_dim = obs;
    ckpt.act_dim = act;
    ckpt.max_ep_len = 1000;
    ckpt.state_mean = vec![0.1; obs];
    ckpt.state_std = vec![0.9; obs];
    ckpt.rtg_scale = 100.0;
    ckpt.rtg_range = Some((-50.0, 400.0));
    let device = Device::flex();
    device.seed(3);
    let model = ckpt.model_config().init(&device);
    ckpt.weights = weights_bytes(&model).unwrap();
    ckpt
}

fn opts(env: EnvName, mode: Mode) -> EvalOptions {
    EvalOptions {
        env,
        episodes: 3,
        seed: 11,
        mode,
        max_steps: Some(25),
        record: false,
        cancel: Default::default(),
    }
}

fn assert_same_actions(a: &pdt_eval::Evaluation, b: &pdt_eval::Evaluation) {
    assert_eq!(a.actions.len(), b.actions.len());
    for (ea, eb) in a.actions.iter().zip(&b.actions) {
        assert_eq!(ea.len(), eb.len(), "episode lengths");
        for (x, y) in ea.iter().flatten().zip(eb.iter().flatten()) {
            assert!((x - y).abs() < 1e-4, "{x} vs {y}");
        }
    }
    for (x, y) in a.episodes.iter().zip(&b.episodes) {
        assert_eq!(x.length, y.length);
        assert!(
            (x.ret - y.ret).abs() < 1e-3 * (1.0 + x.ret.abs()),
            "{} vs {}",
            x.ret,
            y.ret
        );
    }
}

#[test]
fn the_fast_path_chooses_the_reference_loops_actions() {
    let hopper = EnvName {
        id: EnvId::Hopper,
        version: Version::V4,
    };
    let path = Path::new("test.mpk");
    let ckpt = checkpoint(Kind::Finetune, EnvId::Hopper, 11, 3);
    let policy = Policy::from_artifact(&ckpt, path).unwrap();
    for mode in [Mode::Pdt { samples: 50 }, Mode::Dt { target: 250.0 }] {
        let fast = policy.evaluate(&opts(hopper, mode), path).unwrap();
        let slow = rollout_reference(&policy, &opts(hopper, mode), path).unwrap();
        assert!(
            fast.env_steps > 3 * 4,
            "the context window must slide: {}",
            fast.env_steps
        );
        assert_same_actions(&fast, &slow);
    }
    // Reward-free checkpoints run with RTG masked (and refuse PDT mode).
    let pre = checkpoint(Kind::Pretrain, EnvId::Hopper, 11, 3);
    let policy = Policy::from_artifact(&pre, path).unwrap();
    let mode = Mode::Dt { target: 0.0 };
    let fast = policy.evaluate(&opts(hopper, mode), path).unwrap();
    let slow = rollout_reference(&policy, &opts(hopper, mode), path).unwrap();
    assert_same_actions(&fast, &slow);
    let err = policy
        .evaluate(&opts(hopper, Mode::Pdt { samples: 10 }), path)
        .unwrap_err();
    assert!(err.to_string().contains("--mode dt"), "{err}");

    // Chen et al.'s return-first DT acts in one pass with the target as R_t.
    let dt = checkpoint_in(
        Kind::Dt,
        EnvId::Hopper,
        11,
        3,
        Some(TokenOrder::ReturnFirst),
    );
    let policy = Policy::from_artifact(&dt, path).unwrap();
    let mode = Mode::Dt { target: 250.0 };
    let fast = policy.evaluate(&opts(hopper, mode), path).unwrap();
    let slow = rollout_reference(&policy, &opts(hopper, mode), path).unwrap();
    assert_same_actions(&fast, &slow);
    // ... and the target is read: another one acts otherwise.
    let other = policy
        .evaluate(&opts(hopper, Mode::Dt { target: -40.0 }), path)
        .unwrap();
    assert_ne!(fast.actions, other.actions);
}

#[test]
fn evaluation_is_reproducible_and_seeded() {
    let path = Path::new("test.mpk");
    let env = EnvName::parse("maze2d-umaze").unwrap();
    let ckpt = checkpoint(Kind::Finetune, EnvId::Maze2dUmaze, 4, 2);
    let policy = Policy::from_artifact(&ckpt, path).unwrap();
    let mode = Mode::Pdt { samples: 20 };
    let a = policy.evaluate(&opts(env, mode), path).unwrap();
    let b = policy.evaluate(&opts(env, mode), path).unwrap();
    assert_eq!(a.actions, b.actions);
    let mut other = opts(env, mode);
    other.seed = 12;
    assert_ne!(policy.evaluate(&other, path).unwrap().actions, a.actions);
}

#[test]
fn a_checkpoint_for_other_dims_is_refused_with_both_shapes() {
    let path = Path::new("walker.mpk");
    let ckpt = checkpoint(Kind::Finetune, EnvId::Walker2d, 17, 6);
    let policy = Policy::from_artifact(&ckpt, path).unwrap();
    let hopper = EnvName::parse("hopper").unwrap();
    let err = policy
        .evaluate(&opts(hopper, Mode::Dt { target: 1.0 }), path)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("walker.mpk")
            && err.contains("obs 17 / act 6")
            && err.contains("obs 11 / act 3"),
        "{err}"
    );
}

#[test]
fn an_episode_driven_from_outside_takes_the_actions_evaluate_takes() {
    let path = Path::new("test.mpk");
    let ckpt = checkpoint(Kind::Finetune, EnvId::Hopper, 11, 3);
    let policy = Policy::from_artifact(&ckpt, path).unwrap();
    let hopper = EnvName::parse("hopper").unwrap();
    for mode in [Mode::Pdt { samples: 30 }, Mode::Dt { target: 250.0 }] {
        let mut one = opts(hopper, mode);
        one.episodes = 1;
        let reference = policy.evaluate(&one, path).unwrap();
        // The caller's own loop: its env, reset with the evaluation's seed.
        let mut env = pdt_env::make_env(hopper).unwrap();
        let mut obs = env.reset(Some(one.seed));
        let mut episode = policy.episode(mode, one.seed, path).unwrap();
        let (mut reward, mut actions) = (0.0, Vec::new());
        while actions.len() < 25 {
            let action = policy.act(&mut episode, &obs, reward, path).unwrap();
            let step = env.step(&action).unwrap();
            actions.push(action);
            (obs, reward) = (step.obs, step.reward);
            if step.terminated || step.truncated {
                break;
            }
        }
        assert_eq!(episode.len(), actions.len());
        assert_eq!(actions, reference.actions[0], "{mode}");
    }
    let mut episode = policy.episode(Mode::Dt { target: 1.0 }, 0, path).unwrap();
    let err = policy.act(&mut episode, &[0.0; 4], 0.0, path).unwrap_err();
    assert!(err.to_string().contains("11"), "{err}");
    let pre =
        Policy::from_artifact(&checkpoint(Kind::Pretrain, EnvId::Hopper, 11, 3), path).unwrap();
    assert!(pre.episode(Mode::Pdt { samples: 5 }, 0, path).is_err());
}

#[test]
fn a_pretrained_model_reads_returns_as_it_was_trained() {
    // `rtg_mask = false` pre-training (paper Table 2) lets attention see the (zero) RTG tokens;
    // its rollouts must too, so they differ from the masked reading of the same weights. A
    // reward-free model never saw a return: the target changes nothing either way.
    let path = Path::new("pre.mpk");
    let hopper = EnvName::parse("hopper").unwrap();
    // One set of weights for every reading (the backend RNG is shared by parallel tests).
    let weights = checkpoint(Kind::Pretrain, EnvId::Hopper, 11, 3);
    let run = |rtg_mask: bool, target: f64| {
        let mut a = weights.clone();
        a.config.train.rtg_mask = rtg_mask;
        let policy = Policy::from_artifact(&a, path).unwrap();
        let o = opts(hopper, Mode::Dt { target });
        policy.evaluate(&o, path).unwrap().actions
    };
    let (visible, masked) = (run(false, 0.0), run(true, 0.0));
    assert_ne!(visible, masked, "an unmasked pre-training is read unmasked");
    assert_eq!(visible, run(false, 3000.0), "RTG inputs stay zero");
    assert_eq!(masked, run(true, 3000.0));
}

#[test]
fn a_checkpoint_written_before_the_artifact_split_still_acts() {
    // Written by `pdt finetune` when pdt-train owned the checkpoint type (tiny model, 3 steps).
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../pdt-model/tests/fixtures/finetune-v1.mpk");
    let policy = Policy::read(&path).unwrap();
    assert_eq!(
        (policy.kind, policy.env, policy.state_dim, policy.act_dim),
        (Kind::Finetune, EnvId::Hopper, 11, 3)
    );
    let hopper = EnvName::parse("hopper").unwrap();
    let mut o = opts(hopper, Mode::Pdt { samples: 10 });
    (o.episodes, o.seed, o.max_steps) = (2, 0, Some(5));
    let ev = policy.evaluate(&o, &path).unwrap();
    // `pdt eval --episodes 2 --max-steps 5 --seed 0` gave 5.0088 on the day it was written.
    let mean = ev.episodes.iter().map(|e| e.ret).sum::<f64>() / 2.0;
    assert!((mean - 5.008764).abs() < 1e-3, "{mean}");
}

#[test]
fn cancelling_stops_an_evaluation() {
    let path = Path::new("test.mpk");
    let policy = Policy::from_artifact(&checkpoint(Kind::Dt, EnvId::Hopper, 11, 3), path).unwrap();
    let o = opts(
        EnvName::parse("hopper").unwrap(),
        Mode::Dt { target: 100.0 },
    );
    let cancel = o.cancel.clone();
    let err = policy
        .evaluate_with(&o, path, &|t, _| {
            if t == 3 {
                cancel.cancel();
            }
        })
        .unwrap_err();
    assert!(
        matches!(err, pdt_eval::EvalError::Interrupted { step: 4 }),
        "{err}"
    );
}

#[test]
fn kitchen_is_rewarded_by_the_rule_its_data_were_labelled_by() {
    let kitchen = EnvName {
        id: EnvId::Kitchen,
        version: Version::V4,
    };
    let path = Path::new("kitchen.mpk");
    // The kettle on its burner and the slide cabinet open: the second and fourth target tasks,
    // not the microwave the paper's order starts with.
    let rewards = |rule: Option<&str>| {
        let mut ckpt = checkpoint(Kind::Finetune, EnvId::Kitchen, 60, 9);
        ckpt.dataset.kitchen_reward = rule.map(String::from);
        let policy = Policy::from_artifact(&ckpt, path).unwrap();
        let mut env = policy.make_env(kitchen).unwrap();
        env.reset(Some(0));
        let mut qpos = env.qpos();
        qpos[23..30].copy_from_slice(&[-0.23, 0.75, 1.62, 0.99, 0.0, 0.0, -0.06]);
        qpos[19] = 0.37;
        env.set_state(&qpos, &vec![0.0; 29]).unwrap();
        (0..3)
            .map(|_| env.step(&[0.0; 9]).unwrap().reward)
            .collect::<Vec<_>>()
    };
    assert_eq!(rewards(Some("count")), [2.0, 2.0, 2.0]);
    assert_eq!(rewards(Some("once")), [2.0, 0.0, 0.0]);
    assert_eq!(rewards(Some("ordered")), [0.0, 0.0, 0.0]);
    // Checkpoints that do not say are rewarded as the paper labels.
    assert_eq!(rewards(None), [0.0, 0.0, 0.0]);
    let mut ckpt = checkpoint(Kind::Finetune, EnvId::Kitchen, 60, 9);
    ckpt.dataset.kitchen_reward = Some("sometimes".into());
    let err = Policy::from_artifact(&ckpt, path)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("kitchen_reward") && err.contains("sometimes"),
        "{err}"
    );
}
