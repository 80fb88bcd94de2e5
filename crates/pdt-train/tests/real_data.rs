//! Fine-tuning on real collected data (the shipped `datasets/hopper-medium-replay`, recorded in
//! MuJoCo by `pdt collect`): the pre-trained action skill must survive the RTG loss.

use std::path::PathBuf;

use burn::prelude::*;
use pdt_data::{Dataset, RewardFreeDataset};
use pdt_train::{
    Checkpoint, Kind, RtgGradient, RunOptions, Summary, TrainConfig, finetune, pretrain,
};

fn hopper_pool() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../datasets/hopper-medium-replay")
}

/// `configs/demo.toml`'s model and optimiser, logged often enough for the early/late windows.
fn demo(steps: u64) -> TrainConfig {
    let mut cfg = TrainConfig::default();
    cfg.model.embed_dim = 64;
    cfg.model.n_layer = 2;
    cfg.model.context = 10;
    cfg.model.rtg_bins = 32;
    cfg.train.batch_size = 32;
    cfg.train.lr = 3e-4;
    cfg.train.warmup_steps = 50;
    cfg.train.log_every = 10;
    cfg.train.threads = 2;
    cfg.train.steps = steps;
    cfg
}

#[test]
fn fine_tuning_with_the_default_rule_does_not_unlearn_the_actions() {
    let tmp = tempfile::tempdir().unwrap();
    let device = Device::flex().autodiff();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .unwrap();
    pool.install(|| {
        let pre_out = tmp.path().join("pre.mpk");
        let free = RewardFreeDataset::open(hopper_pool()).unwrap();
        pretrain(
            &free,
            &demo(500),
            Kind::Pretrain,
            &RunOptions::new(&pre_out),
            &device,
            &(),
        )
        .unwrap();
        let pre = Checkpoint::read(&pre_out).unwrap();
        let data = Dataset::open(hopper_pool()).unwrap();
        let run = |name: &str, rule: Option<RtgGradient>| -> Summary {
            let mut cfg = demo(600);
            if let Some(r) = rule {
                cfg.finetune.rtg_gradient = r;
            }
            let out = tmp.path().join(name);
            finetune(
                &data,
                Some((&pre, &pre_out)),
                &cfg,
                &RunOptions::new(&out),
                &device,
                &(),
            )
            .unwrap()
        };
        let default = run("default.mpk", None);
        let (early, late) = (
            default.loss_action_early.unwrap(),
            default.loss_action_late.unwrap(),
        );
        assert!(
            late <= early && !default.action_loss_grew(),
            "default fine-tuning: action MSE {early} -> {late} on the labelled trajectories"
        );
        // The failure the default avoids (docs/SCIENCE.md): Eq. 2 summed and clipped as one
        // gradient lets the cross-entropy steer the trunk, and the action loss stalls or rises.
        let joint = run("joint.mpk", Some(RtgGradient::Joint));
        let joint_late = joint.loss_action_late.unwrap();
        assert!(
            joint_late > 2.0 * late,
            "joint: action MSE {:?} -> {joint_late}, default ends at {late}",
            joint.loss_action_early
        );
    });
}
