//! Training end to end on small synthetic datasets in the real format: determinism, reward-free
//! pre-training, learning, checkpoints, resume, freezing.

use std::path::{Path, PathBuf};

use burn::prelude::*;
use pdt_data::{Dataset, EnvId, RewardFreeDataset, synthetic};
use pdt_model::TokenOrder;
use pdt_train::{
    Checkpoint, Freeze, Kind, RtgGradient, RunOptions, TrainConfig, TrainError, finetune, pretrain,
};

/// The backend RNG is process-global: runs in one test binary must not interleave.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn tiny(steps: u64) -> TrainConfig {
    let mut cfg = TrainConfig::default();
    cfg.model.embed_dim = 16;
    cfg.model.n_layer = 1;
    cfg.model.context = 6;
    cfg.model.rtg_bins = 8;
    cfg.train.steps = steps;
    cfg.train.batch_size = 8;
    cfg.train.warmup_steps = 5;
    cfg.train.log_every = 5;
    cfg.train.lr = 1e-3;
    cfg.finetune.trajectories = pdt_data::Subset::Count(10);
    cfg
}

fn dataset(dir: &Path, name: &str, seed: u32) -> PathBuf {
    synthetic::write_dataset(
        dir,
        name,
        &synthetic::d4rl_like(40, 4, 2, seed),
        EnvId::Hopper,
        64 << 20,
    )
    .unwrap()
}

fn device() -> Device {
    Device::flex().autodiff()
}

fn sha(path: &Path) -> String {
    Checkpoint::read(path).unwrap().artifact.weights_sha256()
}

#[test]
fn same_seed_gives_identical_weights_and_another_seed_does_not() {
    let _g = serial();
    let tmp = tempfile::tempdir().unwrap();
    let data = RewardFreeDataset::open(dataset(tmp.path(), "d", 0)).unwrap();
    let run = |name: &str, seed: u64| {
        let mut cfg = tiny(12);
        cfg.train.seed = seed;
        let out = tmp.path().join(name);
        let s = pretrain(
            &data,
            &cfg,
            Kind::Pretrain,
            &RunOptions::new(&out),
            &device(),
            &(),
        )
        .unwrap();
        assert_eq!(s.weights_sha256, sha(&out));
        s.weights_sha256
    };
    assert_eq!(run("a.mpk", 1), run("b.mpk", 1));
    assert_ne!(run("a2.mpk", 1), run("c.mpk", 2));
}

#[test]
fn pretraining_ignores_rewards() {
    let _g = serial();
    let tmp = tempfile::tempdir().unwrap();
    let src = synthetic::d4rl_like(40, 4, 2, 3);
    let mut scrambled = src.clone();
    scrambled.rewards.reverse();
    scrambled
        .rewards
        .iter_mut()
        .for_each(|r| *r = *r * -7.0 + 3.0);
    let a = synthetic::write_dataset(tmp.path(), "a", &src, EnvId::Hopper, 64 << 20).unwrap();
    let b = synthetic::write_dataset(tmp.path(), "b", &scrambled, EnvId::Hopper, 64 << 20).unwrap();
    let cfg = tiny(10);
    let train = |dir: &Path, out: &str| {
        let data = RewardFreeDataset::open(dir).unwrap();
        pretrain(
            &data,
            &cfg,
            Kind::Pretrain,
            &RunOptions::new(tmp.path().join(out)),
            &device(),
            &(),
        )
        .unwrap()
        .weights_sha256
    };
    assert_eq!(train(&a, "a.mpk"), train(&b, "b.mpk"));
    // Fine-tuning does read rewards: the same two datasets now give different weights.
    let pre = Checkpoint::read(&tmp.path().join("a.mpk")).unwrap();
    let tune = |dir: &Path, out: &str| {
        let data = Dataset::open(dir).unwrap();
        let init = Some((&pre, tmp.path().join("a.mpk")));
        let init = init.as_ref().map(|(c, p)| (*c, p.as_path()));
        finetune(
            &data,
            init,
            &cfg,
            &RunOptions::new(tmp.path().join(out)),
            &device(),
            &(),
        )
        .unwrap()
        .weights_sha256
    };
    assert_ne!(tune(&a, "fa.mpk"), tune(&b, "fb.mpk"));
}

#[test]
fn every_kind_of_run_learns_its_targets() {
    let _g = serial();
    let tmp = tempfile::tempdir().unwrap();
    let dir = dataset(tmp.path(), "d", 1);
    let first_and_last = |run_dir: &Path| {
        let text = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
        let rows: Vec<serde_json::Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let get = |r: &serde_json::Value, k: &str| r[k].as_f64();
        let (a, b) = (&rows[0], &rows[rows.len() - 1]);
        for key in [
            "step",
            "loss_action",
            "lr",
            "grad_norm",
            "steps_per_s",
            "wall_time",
        ] {
            assert!(get(a, key).is_some(), "metrics lack {key}: {a}");
        }
        (
            get(a, "loss_action").unwrap(),
            get(b, "loss_action").unwrap(),
            get(a, "loss_rtg"),
            get(b, "loss_rtg"),
        )
    };
    let pool = RewardFreeDataset::open(&dir).unwrap();
    let pre_out = tmp.path().join("pre.mpk");
    let cfg = tiny(150);
    pretrain(
        &pool,
        &cfg,
        Kind::Pretrain,
        &RunOptions::new(&pre_out),
        &device(),
        &(),
    )
    .unwrap();
    let (a0, a1, _, _) = first_and_last(&pre_out.with_extension("run"));
    assert!(a1 < 0.7 * a0, "pre-training action MSE {a0} -> {a1}");

    let data = Dataset::open(&dir).unwrap();
    let pre = Checkpoint::read(&pre_out).unwrap();
    // Fine-tunes under `rule`; the summary and the first and last logged RTG cross-entropy.
    let tune = |name: &str, rule: RtgGradient| {
        let mut c = cfg.clone();
        c.finetune.rtg_gradient = rule;
        let out = tmp.path().join(name);
        let s = finetune(
            &data,
            Some((&pre, &pre_out)),
            &c,
            &RunOptions::new(&out),
            &device(),
            &(),
        )
        .unwrap();
        let (_, _, r0, r1) = first_and_last(&out.with_extension("run"));
        (s, r0.unwrap(), r1.unwrap())
    };
    // Under the default rule the RTG head is a linear read-out of features the action loss
    // shapes, and learns slowly; under `joint` the trunk learns returns too (docs/SCIENCE.md).
    let (_, r0, r1) = tune("ft-detached.mpk", RtgGradient::Detached);
    assert!(
        r1 < r0,
        "detached fine-tuning RTG cross-entropy {r0} -> {r1}"
    );
    let (s, r0, r1) = tune("ft.mpk", RtgGradient::Joint);
    // ln(8) = 2.08 is the uniform guess; the labelled returns-to-go are learnable from the state.
    assert!(
        r1 < 0.9 * r0,
        "joint fine-tuning RTG cross-entropy {r0} -> {r1}"
    );
    let ft_out = tmp.path().join("ft.mpk");
    let ft = Checkpoint::read(&ft_out).unwrap();
    assert_eq!(ft.artifact.kind, Kind::Finetune);
    assert_eq!(
        ft.artifact.pretrained_from.as_deref(),
        Some(pre.artifact.weights_sha256().as_str())
    );
    assert_eq!(
        ft.artifact.dataset.labelled.as_ref().map(Vec::len),
        Some(10)
    );
    assert!(ft.artifact.rtg_range.is_some() && pre.artifact.rtg_range.is_none());
    assert!(s.loss_rtg.is_some());

    let dt_out = tmp.path().join("dt.mpk");
    let s = finetune(&data, None, &cfg, &RunOptions::new(&dt_out), &device(), &()).unwrap();
    assert_eq!((s.kind, s.loss_rtg), (Kind::Dt, None));
    let (d0, d1, _, _) = first_and_last(&dt_out.with_extension("run"));
    assert!(d1 < 0.7 * d0, "DT action MSE {d0} -> {d1}");
    // The DT baseline takes Chen et al.'s order and says so; PDT keeps its own.
    let order = |path: &Path| {
        Checkpoint::read(path)
            .unwrap()
            .artifact
            .config
            .model
            .token_order
    };
    assert_eq!(order(&dt_out), Some(TokenOrder::ReturnFirst));
    assert_eq!(order(&pre_out), Some(TokenOrder::StateFirst));
    assert_eq!(order(&ft_out), Some(TokenOrder::StateFirst));

    // An RTG head cannot be read before R_t in the return-first order: refused, with the fix.
    let mut rf = tiny(5);
    rf.model.token_order = Some(TokenOrder::ReturnFirst);
    let rf_out = tmp.path().join("pre-rf.mpk");
    pretrain(
        &pool,
        &rf,
        Kind::Pretrain,
        &RunOptions::new(&rf_out),
        &device(),
        &(),
    )
    .unwrap();
    let rf_pre = Checkpoint::read(&rf_out).unwrap();
    let err = finetune(
        &data,
        Some((&rf_pre, &rf_out)),
        &rf,
        &RunOptions::new(tmp.path().join("ft-rf.mpk")),
        &device(),
        &(),
    )
    .unwrap_err();
    assert!(
        matches!(err, TrainError::BadSetting { .. }) && err.to_string().contains("state-first"),
        "{err}"
    );

    let bc_out = tmp.path().join("bc.mpk");
    let s = pretrain(
        &pool,
        &cfg,
        Kind::Bc,
        &RunOptions::new(&bc_out),
        &device(),
        &(),
    )
    .unwrap();
    assert_eq!(s.kind, Kind::Bc);
    assert!(s.steps_per_s > 0.0 && s.n_params > 0);
}

#[test]
fn bad_checkpoints_are_refused_with_their_path() {
    let _g = serial();
    let tmp = tempfile::tempdir().unwrap();
    let dir = dataset(tmp.path(), "d", 2);
    let out = tmp.path().join("pre.mpk");
    pretrain(
        &RewardFreeDataset::open(&dir).unwrap(),
        &tiny(3),
        Kind::Pretrain,
        &RunOptions::new(&out),
        &device(),
        &(),
    )
    .unwrap();
    let bytes = std::fs::read(&out).unwrap();

    let cut = tmp.path().join("cut.mpk");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let err = Checkpoint::read(&cut).unwrap_err().to_string();
    assert!(
        err.contains("cut.mpk") && err.contains("truncated"),
        "{err}"
    );

    let foreign = tmp.path().join("foreign.mpk");
    std::fs::write(
        &foreign,
        rmp_serde::to_vec_named(&serde_json::json!({"format": "other", "version": 1})).unwrap(),
    )
    .unwrap();
    let err = Checkpoint::read(&foreign).unwrap_err().to_string();
    assert!(
        err.contains("foreign.mpk") && err.contains("format 'other'"),
        "{err}"
    );

    // A checkpoint for obs 4 / act 2 on data with obs 5 / act 3.
    let other = synthetic::write_dataset(
        tmp.path(),
        "o",
        &synthetic::d4rl_like(20, 5, 3, 0),
        EnvId::Hopper,
        1 << 20,
    )
    .unwrap();
    let pre = Checkpoint::read(&out).unwrap();
    let err = finetune(
        &Dataset::open(&other).unwrap(),
        Some((&pre, &out)),
        &tiny(3),
        &RunOptions::new(tmp.path().join("ft.mpk")),
        &device(),
        &(),
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            TrainError::Artifact(pdt_model::ArtifactError::Mismatch { .. })
        ),
        "{err}"
    );
    assert!(err.to_string().contains("obs 4 / act 2"), "{err}");

    // An existing output is kept unless --force or --resume.
    let err = pretrain(
        &RewardFreeDataset::open(&dir).unwrap(),
        &tiny(3),
        Kind::Pretrain,
        &RunOptions::new(&out),
        &device(),
        &(),
    )
    .unwrap_err();
    assert!(err.to_string().contains("--force"), "{err}");
}

#[test]
fn resume_continues_from_the_saved_step() {
    let _g = serial();
    let tmp = tempfile::tempdir().unwrap();
    let data = RewardFreeDataset::open(dataset(tmp.path(), "d", 4)).unwrap();
    let out = tmp.path().join("pre.mpk");
    pretrain(
        &data,
        &tiny(10),
        Kind::Pretrain,
        &RunOptions::new(&out),
        &device(),
        &(),
    )
    .unwrap();
    let mut opts = RunOptions::new(&out);
    opts.resume = true;
    let s = pretrain(&data, &tiny(16), Kind::Pretrain, &opts, &device(), &()).unwrap();
    assert_eq!((s.resumed_from, s.steps), (10, 16));
    assert_eq!(Checkpoint::read(&out).unwrap().step, 16);
    let lines = std::fs::read_to_string(out.with_extension("run").join("metrics.jsonl")).unwrap();
    assert!(
        lines.lines().count() >= 3,
        "metrics are appended on resume: {lines}"
    );
    // Sampler position, optimizer state and dropout keys all carry over: stopping at step 10
    // and resuming gives the weights of one uninterrupted run.
    let straight = tmp.path().join("straight.mpk");
    let s2 = pretrain(
        &data,
        &tiny(16),
        Kind::Pretrain,
        &RunOptions::new(&straight),
        &device(),
        &(),
    )
    .unwrap();
    assert_eq!(s.weights_sha256, s2.weights_sha256);
    // Resumed at its end (killed after its last save, before its result was out), a run takes
    // no step; its summary's numbers are still numbers (a NaN is JSON's `null`, which the
    // experiment's reader refuses): its log's last losses, and no rate.
    let end = pretrain(&data, &tiny(16), Kind::Pretrain, &opts, &device(), &()).unwrap();
    assert_eq!((end.resumed_from, end.steps), (16, 16));
    assert_eq!(end.loss_action, s.loss_action);
    assert_eq!(
        (end.steps_per_s, end.weights_sha256),
        (0.0, s.weights_sha256.clone())
    );
    // A corrupt sampler position is refused, not read as 0 (a silently restarted batch stream).
    let mut corrupt = Checkpoint::read(&out).unwrap();
    corrupt.sampler_word_pos = "12x".into();
    let bad = tmp.path().join("bad.mpk");
    corrupt.write(&bad).unwrap();
    let mut bad_opts = RunOptions::new(&bad);
    bad_opts.resume = true;
    let err = pretrain(&data, &tiny(20), Kind::Pretrain, &bad_opts, &device(), &()).unwrap_err();
    assert!(
        err.to_string().contains("bad.mpk") && err.to_string().contains("'12x'"),
        "{err}"
    );
    assert_eq!(
        Checkpoint::read(&bad).unwrap().step,
        16,
        "the refused checkpoint is untouched"
    );
    // A different model cannot resume this checkpoint.
    let mut other = tiny(20);
    other.model.embed_dim = 8;
    let err = pretrain(&data, &other, Kind::Pretrain, &opts, &device(), &()).unwrap_err();
    assert!(err.to_string().contains("config differs"), "{err}");
}

#[test]
fn frozen_attention_stays_put_while_the_rest_trains() {
    let _g = serial();
    let tmp = tempfile::tempdir().unwrap();
    let dir = dataset(tmp.path(), "d", 5);
    let pre_out = tmp.path().join("pre.mpk");
    pretrain(
        &RewardFreeDataset::open(&dir).unwrap(),
        &tiny(5),
        Kind::Pretrain,
        &RunOptions::new(&pre_out),
        &device(),
        &(),
    )
    .unwrap();
    let pre = Checkpoint::read(&pre_out).unwrap();
    let mut cfg = tiny(5);
    cfg.finetune.freeze = Freeze::Attention;
    let ft_out = tmp.path().join("ft.mpk");
    finetune(
        &Dataset::open(&dir).unwrap(),
        Some((&pre, &pre_out)),
        &cfg,
        &RunOptions::new(&ft_out),
        &device(),
        &(),
    )
    .unwrap();
    let tensors = |c: &Checkpoint| {
        let n = u64::from_le_bytes(c.artifact.weights[..8].try_into().unwrap()) as usize;
        let header: serde_json::Value =
            serde_json::from_slice(&c.artifact.weights[8..8 + n]).unwrap();
        let data = &c.artifact.weights[8 + n..];
        header
            .as_object()
            .unwrap()
            .iter()
            .filter(|(k, _)| *k != "__metadata__")
            .map(|(k, v)| {
                let off = v["data_offsets"].as_array().unwrap();
                let (a, b) = (
                    off[0].as_u64().unwrap() as usize,
                    off[1].as_u64().unwrap() as usize,
                );
                (k.clone(), data[a..b].to_vec())
            })
            .collect::<std::collections::BTreeMap<_, _>>()
    };
    let (before, after) = (tensors(&pre), tensors(&Checkpoint::read(&ft_out).unwrap()));
    for (name, w) in &before {
        if name.contains(".attn.") {
            assert_eq!(w, &after[name], "{name} is frozen");
        }
    }
    assert_ne!(
        before["blocks.0.mlp.c_fc.weight"],
        after["blocks.0.mlp.c_fc.weight"]
    );
    assert_ne!(
        before["predict_action.weight"],
        after["predict_action.weight"]
    );
}

/// The data-parallel step (one batch slice per thread, gradients summed) trains the same model
/// as one thread does: without dropout, 1, 2 and 3 slices give the same weights up to float
/// rounding (the slices' losses are normalised by the whole batch, so their sum is its loss).
#[test]
fn batch_slices_per_thread_sum_to_the_whole_batch_gradient() {
    let _g = serial();
    let tmp = tempfile::tempdir().unwrap();
    let data = RewardFreeDataset::open(dataset(tmp.path(), "d", 6)).unwrap();
    let weights = |threads: usize| {
        let mut cfg = tiny(8);
        cfg.model.dropout = 0.0;
        let out = tmp.path().join(format!("t{threads}.mpk"));
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            pretrain(
                &data,
                &cfg,
                Kind::Pretrain,
                &RunOptions::new(&out),
                &device(),
                &(),
            )
        })
        .unwrap();
        let c = Checkpoint::read(&out).unwrap();
        (c.artifact.weights_sha256(), weights_f32(&c))
    };
    let (sha1, w1) = weights(1);
    for threads in [2, 3] {
        let (sha, w) = weights(threads);
        assert_ne!(
            sha, sha1,
            "{threads} slices should differ in rounding at least"
        );
        let worst = w1
            .iter()
            .zip(&w)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst < 1e-4,
            "{threads} threads: largest weight difference {worst}"
        );
    }
}

/// Every weight of a checkpoint, in safetensors order.
fn weights_f32(c: &Checkpoint) -> Vec<f32> {
    let n = u64::from_le_bytes(c.artifact.weights[..8].try_into().unwrap()) as usize;
    c.artifact.weights[8 + n..]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

/// Every weight of a checkpoint by parameter path (`predict_rtg.weight`), from the safetensors
/// header.
fn named_weights(c: &Checkpoint) -> std::collections::BTreeMap<String, Vec<f32>> {
    let n = u64::from_le_bytes(c.artifact.weights[..8].try_into().unwrap()) as usize;
    let header: serde_json::Map<String, serde_json::Value> =
        serde_json::from_slice(&c.artifact.weights[8..8 + n]).unwrap();
    let data = &c.artifact.weights[8 + n..];
    header
        .into_iter()
        .filter(|(k, _)| k != "__metadata__")
        .map(|(k, v)| {
            let o = &v["data_offsets"];
            let (a, b) = (
                o[0].as_u64().unwrap() as usize,
                o[1].as_u64().unwrap() as usize,
            );
            let w = data[a..b]
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                .collect();
            (k, w)
        })
        .collect()
}

/// A synthetic dataset in `tmp` pre-trained for `steps`: the checkpoint's path, the checkpoint,
/// and the labelled view of the same data.
fn pretrained(tmp: &Path, seed: u32, steps: u64) -> (PathBuf, Checkpoint, Dataset) {
    let dir = dataset(tmp, "d", seed);
    let pool = RewardFreeDataset::open(&dir).unwrap();
    let pre_out = tmp.join("pre.mpk");
    pretrain(
        &pool,
        &tiny(steps),
        Kind::Pretrain,
        &RunOptions::new(&pre_out),
        &device(),
        &(),
    )
    .unwrap();
    let pre = Checkpoint::read(&pre_out).unwrap();
    (pre_out, pre, Dataset::open(&dir).unwrap())
}

#[test]
fn detached_rtg_loss_trains_the_action_path_exactly_as_without_the_rtg_head() {
    let _g = serial();
    let tmp = tempfile::tempdir().unwrap();
    let (pre_out, pre, data) = pretrained(tmp.path(), 3, 20);
    let run = |name: &str, edit: &dyn Fn(&mut TrainConfig)| {
        let mut cfg = tiny(30);
        edit(&mut cfg);
        let out = tmp.path().join(name);
        finetune(
            &data,
            Some((&pre, &pre_out)),
            &cfg,
            &RunOptions::new(&out),
            &device(),
            &(),
        )
        .unwrap();
        named_weights(&Checkpoint::read(&out).unwrap())
    };
    let detached = run("det.mpk", &|c| {
        c.finetune.rtg_gradient = RtgGradient::Detached
    });
    let no_head = run("none.mpk", &|c| c.finetune.rtg_head = false);
    let joint = run("joint.mpk", &|c| {
        c.finetune.rtg_gradient = RtgGradient::Joint
    });
    let pre_w = named_weights(&pre);
    for (name, w) in &detached {
        if name.starts_with("predict_rtg") {
            assert_ne!(w, &no_head[name], "{name}: the RTG head learns");
        } else {
            assert_eq!(w, &no_head[name], "{name}: the action path is the same");
        }
    }
    let moved = |a: &Vec<f32>, b: &Vec<f32>| a.iter().zip(b).any(|(x, y)| x != y);
    assert!(
        moved(
            &joint["blocks.0.attn.c_attn.weight"],
            &detached["blocks.0.attn.c_attn.weight"]
        ),
        "the joint rule lets the RTG loss into the trunk"
    );
    assert!(moved(
        &detached["blocks.0.attn.c_attn.weight"],
        &pre_w["blocks.0.attn.c_attn.weight"]
    ));
}

#[test]
fn every_rtg_gradient_rule_logs_both_losses_and_their_gradient_norms() {
    let _g = serial();
    let tmp = tempfile::tempdir().unwrap();
    let (pre_out, pre, data) = pretrained(tmp.path(), 4, 10);
    for rule in [
        RtgGradient::Joint,
        RtgGradient::ClipEach,
        RtgGradient::Normalized,
        RtgGradient::Detached,
    ] {
        let mut cfg = tiny(20);
        cfg.finetune.rtg_gradient = rule;
        let out = tmp.path().join(format!("{rule:?}.mpk"));
        let s = finetune(
            &data,
            Some((&pre, &pre_out)),
            &cfg,
            &RunOptions::new(&out),
            &device(),
            &(),
        )
        .unwrap();
        assert!(
            s.loss_action_early.is_some() && s.loss_action_late.is_some(),
            "{rule:?}"
        );
        let text =
            std::fs::read_to_string(out.with_extension("run").join("metrics.jsonl")).unwrap();
        for line in text.lines() {
            let m: serde_json::Value = serde_json::from_str(line).unwrap();
            let (g, ga, gr) = (
                m["grad_norm"].as_f64().unwrap(),
                m["grad_norm_action"].as_f64().unwrap(),
                m["grad_norm_rtg"].as_f64().unwrap(),
            );
            assert!(ga > 0.0 && gr > 0.0 && g > 0.0, "{rule:?}: {m}");
            if rule == RtgGradient::Joint {
                // rtg_weight 1: the sum's norm is within the triangle of the parts'.
                assert!(
                    g <= (ga + gr) * 1.0001 && g >= (ga - gr).abs() * 0.9999,
                    "{m}"
                );
            }
        }
    }
}

/// An epoch observer that scores each epoch by its step, failing (or asking to stop) at one.
struct Epochs {
    fail_at: Option<u64>,
    cancel: bool,
    seen: std::cell::RefCell<Vec<u64>>,
}

impl pdt_train::Observer<u64> for Epochs {
    fn epoch(
        &self,
        epoch: u64,
        snapshot: &pdt_train::Snapshot,
        cancel: &pdt_data::Cancel,
    ) -> Result<Option<u64>, pdt_train::EpochError> {
        self.seen.borrow_mut().push(epoch);
        if self.fail_at == Some(epoch) {
            if self.cancel {
                cancel.cancel();
            }
            return Err("the simulation went unstable".into());
        }
        Ok(Some(snapshot.step))
    }
}

#[test]
fn an_epoch_that_fails_saves_the_run_and_resume_evaluates_it_again() {
    let _g = serial();
    let tmp = tempfile::tempdir().unwrap();
    let (pre_path, pre, data) = pretrained(tmp.path(), 9, 5);
    let init = Some((&pre, pre_path.as_path()));
    let mut cfg = tiny(12);
    cfg.train.save_every = 1000;
    let straight = tmp.path().join("straight.mpk");
    let mut opts = RunOptions::new(&straight);
    opts.epoch_steps = Some(4);
    let all = Epochs {
        fail_at: None,
        cancel: false,
        seen: Default::default(),
    };
    let s = finetune(&data, init, &cfg, &opts, &device(), &all).unwrap();
    assert_eq!(s.epochs, vec![4, 8, 12]);

    for cancelled in [false, true] {
        let out = tmp.path().join(format!("ft-{cancelled}.mpk"));
        let mut opts = RunOptions::new(&out);
        opts.epoch_steps = Some(4);
        let failing = Epochs {
            fail_at: Some(2),
            cancel: cancelled,
            seen: Default::default(),
        };
        let err = finetune(&data, init, &cfg, &opts, &device(), &failing).unwrap_err();
        // Nothing since the last save is lost: the checkpoint holds the epoch's weights.
        let saved = Checkpoint::read(&out).unwrap();
        assert_eq!((saved.step, saved.pending_epoch), (8, Some(2)), "{err}");
        match cancelled {
            true => assert!(
                matches!(err, TrainError::Interrupted { step: 8, .. }),
                "{err}"
            ),
            false => assert!(
                err.to_string()
                    .contains("epoch 2: the simulation went unstable")
                    && err.to_string().contains(&out.display().to_string()),
                "{err}"
            ),
        }
        // Resuming evaluates epoch 2 first, then goes on; the weights are the uninterrupted run's.
        let mut again = RunOptions::new(&out);
        (again.epoch_steps, again.resume) = (Some(4), true);
        let fine = Epochs {
            fail_at: None,
            cancel: false,
            seen: Default::default(),
        };
        let r = finetune(&data, init, &cfg, &again, &device(), &fine).unwrap();
        // Epoch 1 (step 4) comes back from metrics.jsonl: the score sees every epoch.
        assert_eq!((r.resumed_from, r.epochs.clone()), (8, vec![4, 8, 12]));
        assert_eq!(r.weights_sha256, s.weights_sha256);
        assert_eq!(Checkpoint::read(&out).unwrap().pending_epoch, None);
    }
    // Resuming a stopped evaluation without the epochs that made it is refused.
    let out = tmp.path().join("ft-refused.mpk");
    let mut opts = RunOptions::new(&out);
    opts.epoch_steps = Some(4);
    let failing = Epochs {
        fail_at: Some(1),
        cancel: false,
        seen: Default::default(),
    };
    finetune(&data, init, &cfg, &opts, &device(), &failing).unwrap_err();
    let mut again = RunOptions::new(&out);
    again.resume = true;
    let err = finetune(&data, init, &cfg, &again, &device(), &()).unwrap_err();
    assert!(err.to_string().contains("epoch 1's evaluation"), "{err}");
    assert_eq!(
        Checkpoint::read(&out).unwrap().pending_epoch,
        Some(1),
        "the checkpoint is kept"
    );
}

#[test]
fn a_checkpoint_written_before_the_artifact_split_reads_and_round_trips() {
    // Written by `pdt finetune` when the checkpoint was one flat pdt-train struct.
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../pdt-model/tests/fixtures/finetune-v1.mpk");
    let c = Checkpoint::read(&path).unwrap();
    assert_eq!(
        (c.artifact.kind, c.step, c.sampler_word_pos.as_str()),
        (Kind::Finetune, 3, "12")
    );
    assert_eq!(
        c.artifact.weights_sha256(),
        "81973f13f27767c406fbbf7acf6b1e3136c1961869f1b9cacd5a262da4e8f837"
    );
    assert_eq!(c.config().finetune.trajectories, pdt_data::Subset::Count(3));
    assert_eq!(
        c.artifact.dataset.labelled.as_deref(),
        Some(&[574, 623, 642][..])
    );
    assert_eq!(c.pending_epoch, None);
    c.load_model(&Device::flex(), &path).unwrap();
    // Written again by today's code, it reads back the same.
    let tmp = tempfile::tempdir().unwrap();
    let copy = tmp.path().join("copy.mpk");
    c.write(&copy).unwrap();
    let back = Checkpoint::read(&copy).unwrap();
    assert_eq!(back.artifact.weights, c.artifact.weights);
    assert_eq!(back.optimizer, c.optimizer);
    assert_eq!(back.config(), c.config());
    assert_eq!(
        (back.artifact.state_mean.clone(), back.artifact.rtg_range),
        (c.artifact.state_mean.clone(), c.artifact.rtg_range)
    );
}
