//! A CQL run under the paper's protocol on the shipped hopper data: each epoch's actor is
//! evaluated in MuJoCo, and the checkpoint acts as a policy in pdt-eval, batched and
//! step-by-step alike.

use std::path::{Path, PathBuf};

use burn::prelude::*;
use pdt_data::{Cancel, Dataset, RewardFreeDataset, Subset};
use pdt_eval::{EvalOptions, EvalRequest, Mode, Policy, rollout_reference};
use pdt_job::{EpochEval, EpochScore, epoch_seed, score_of};
use pdt_rl::{RlConfig, RlSummary};
use pdt_train::RunOptions;

fn hopper() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../datasets/hopper-medium-replay")
}

fn tiny() -> RlConfig {
    let mut cfg = RlConfig::default();
    cfg.cql.hidden = 32;
    cfg.cql.layers = 2;
    cfg.cql.n_actions = 3;
    cfg.cql.batch_size = 32;
    cfg.train.steps = 20;
    cfg.train.log_every = 5;
    cfg.train.trajectories = Subset::Count(10);
    cfg
}

fn run(out: &Path, pool: bool) -> RlSummary<EpochScore> {
    let data = Dataset::open(hopper()).unwrap();
    let pool = pool.then(|| RewardFreeDataset::open(hopper()).unwrap());
    let mut opts = RunOptions::new(out);
    opts.epoch_steps = Some(10);
    let request = EvalRequest {
        episodes: 2,
        max_steps: Some(20),
        ..EvalRequest::default()
    };
    let protocol = EpochEval {
        inner: &pdt_job::Silent,
        request: &request,
        out,
        seed: 0,
        report: &|_| (),
    };
    let device = Device::flex().autodiff();
    pdt_rl::train(&data, pool.as_ref(), &tiny(), &opts, &device, &protocol).unwrap()
}

#[test]
fn cql_epochs_are_evaluated_and_the_checkpoint_is_a_policy() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("cql.mpk");
    let s = run(&out, false);
    assert_eq!(s.steps, 20);
    assert_eq!(s.epochs.iter().map(|e| e.epoch).collect::<Vec<_>>(), [1, 2]);
    assert!(s.epochs.iter().all(|e| e.eval.mode.starts_with("actor")));
    assert_eq!(score_of(&s.epochs).unwrap().epochs_averaged, 2);

    let policy = Policy::read(&out).unwrap();
    assert_eq!(policy.kind, pdt_model::Kind::Cql);
    let mode = policy.default_mode(10).unwrap();
    assert_eq!(mode, Mode::Actor);
    let opts = EvalOptions {
        env: pdt_env::EnvName::parse("hopper").unwrap(),
        episodes: 3,
        seed: 4,
        mode,
        max_steps: Some(15),
        record: false,
        cancel: Cancel::default(),
    };
    let fast = policy.evaluate(&opts, &out).unwrap();
    let slow = rollout_reference(&policy, &opts, &out).unwrap();
    // Batched and one at a time, the GEMMs round differently: equal to float precision.
    let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
    assert_eq!(fast.actions.len(), slow.actions.len());
    for (a, b) in fast.actions.iter().zip(&slow.actions) {
        assert_eq!(a.len(), b.len());
        assert!(a.iter().zip(b).all(|(x, y)| close(x, y)));
    }
    assert!(fast.episodes.iter().all(|e| e.length > 0));
    // The last epoch evaluated the weights the checkpoint holds, from its own seed.
    let ev = EvalRequest {
        episodes: 2,
        max_steps: Some(20),
        ..EvalRequest::default()
    };
    let (last, _) = ev
        .run(
            &policy,
            epoch_seed(0, 2),
            false,
            &out,
            &|_, _| (),
            &Cancel::default(),
        )
        .unwrap();
    assert_eq!(last.return_mean, s.epochs[1].eval.return_mean);

    // One episode driven step by step takes the batched path's actions.
    let mut ep = policy.episode(mode, 4, &out).unwrap();
    let mut env = pdt_env::make_env(opts.env).unwrap();
    let mut obs = env.reset(Some(4));
    let mut reward = 0.0;
    for want in &fast.actions[0] {
        let a = policy.act(&mut ep, &obs, reward, &out).unwrap();
        assert!(close(&a, want), "{a:?} vs {want:?}");
        let step = env.step(&a).unwrap();
        (obs, reward) = (step.obs, step.reward);
        if step.terminated {
            break;
        }
    }
    // A transformer's modes are refused in so many words.
    let err = policy
        .episode(Mode::Dt { target: 100.0 }, 0, &out)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("MLP actor"), "{err}");
}

#[test]
fn a_cql_bc_run_imitates_the_pool_and_is_scored_the_same_way() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("cqlbc.mpk");
    let s = run(&out, true);
    assert_eq!(s.kind, pdt_model::Kind::CqlBc);
    assert!(s.pool_pairs.unwrap() > s.labelled_transitions);
    assert!(s.last.unwrap().bc_nll.is_some_and(f32::is_finite));
    assert_eq!(s.epochs.len(), 2);
    assert_eq!(Policy::read(&out).unwrap().kind, pdt_model::Kind::CqlBc);
}

#[test]
fn a_scored_job_evaluates_from_its_evaluation_seed_apart_from_its_training_seed() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("cql.mpk");
    let mut settings = serde_json::Map::new();
    for (k, v) in [
        ("hidden", 32),
        ("layers", 2),
        ("n_actions", 3),
        ("batch_size", 32),
    ] {
        settings.insert(k.into(), v.into());
    }
    settings.insert("seed".into(), 5.into());
    settings.insert("trajectories".into(), "10".into());
    let request = pdt_job::TrainRequest {
        data: hopper(),
        out: out.clone(),
        settings,
        epochs: Some(2),
        steps_per_epoch: Some(10),
        eval_episodes: 2,
        max_steps: Some(20),
        eval_seed: Some(9),
        ..pdt_job::TrainRequest::default()
    };
    let job = request.job(pdt_job::TrainKind::Cql).unwrap();
    let pdt_job::JobResult::Rl(report) = pdt_job::execute(&job, &pdt_job::Quiet).unwrap() else {
        panic!("not a CQL report")
    };
    let policy = Policy::read(&out).unwrap();
    let ev = EvalRequest {
        episodes: 2,
        max_steps: Some(20),
        ..EvalRequest::default()
    };
    let at = |seed| {
        let (e, _) = ev
            .run(&policy, seed, false, &out, &|_, _| (), &Cancel::default())
            .unwrap();
        e.return_mean
    };
    let last = report.summary.epochs[1].eval.return_mean;
    assert_eq!(
        last,
        at(epoch_seed(9, 2)),
        "epoch 2 from the evaluation seed's starts"
    );
    assert_ne!(last, at(epoch_seed(5, 2)), "not from the training seed's");
}
