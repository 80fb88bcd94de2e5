//! The device is a placement choice: one seed trains one run on the CPU (pdt's fused kernels)
//! and on wgpu (burn's generic ops), up to float rounding. Built with the `wgpu` feature only:
//! `just test-wgpu` runs it on lavapipe, Mesa's Vulkan driver on the CPU, which
//! scripts/setup.sh installs where there is no Vulkan driver; any Vulkan GPU does as well.
#![cfg(feature = "wgpu")]

use std::path::{Path, PathBuf};

use burn::prelude::*;
use pdt_data::{Dataset, EnvId, RewardFreeDataset, synthetic};
use pdt_model::{DeviceChoice, PdtConfig, init_seeded, weights_bytes};
use pdt_train::{Checkpoint, Kind, RtgGradient, RunOptions, TrainConfig, finetune, pretrain};

/// The backend RNG is process-global: runs in one test binary must not interleave.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn cpu() -> Device {
    DeviceChoice::Cpu.device(true).expect("the CPU")
}

fn wgpu() -> Device {
    DeviceChoice::Wgpu
        .device(true)
        .unwrap_or_else(|e| panic!("{e} (scripts/setup.sh installs lavapipe)"))
}

/// Twenty logged steps of a small model; every step is compared, so every step is logged.
fn small(dropout: f64) -> TrainConfig {
    let mut cfg = TrainConfig::default();
    cfg.model.embed_dim = 32;
    cfg.model.n_layer = 2;
    cfg.model.n_head = 2;
    cfg.model.context = 8;
    cfg.model.rtg_bins = 16;
    cfg.model.dropout = dropout;
    cfg.train.steps = 20;
    cfg.train.batch_size = 16;
    cfg.train.warmup_steps = 5;
    cfg.train.log_every = 1;
    cfg.train.lr = 1e-3;
    cfg.train.seed = 11;
    cfg.finetune.trajectories = pdt_data::Subset::Count(10);
    cfg.finetune.rtg_gradient = RtgGradient::Joint;
    cfg
}

fn dataset(dir: &Path) -> PathBuf {
    synthetic::write_dataset(
        dir,
        "d",
        &synthetic::d4rl_like(40, 4, 2, 3),
        EnvId::Hopper,
        64 << 20,
    )
    .unwrap()
}

/// `key` of every line of a run's `metrics.jsonl`.
fn column(out: &Path, key: &str) -> Vec<f64> {
    let text = std::fs::read_to_string(out.with_extension("run").join("metrics.jsonl")).unwrap();
    text.lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter_map(|row| row[key].as_f64())
        .collect()
}

/// The largest relative difference between two runs' `key`, step by step.
fn worst(cpu_out: &Path, gpu_out: &Path, key: &str) -> f64 {
    let (a, b) = (column(cpu_out, key), column(gpu_out, key));
    assert_eq!(a.len(), 20, "{key}: {a:?}");
    assert_eq!(a.len(), b.len(), "{key}: {a:?} vs {b:?}");
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs() / x.abs().max(1e-6))
        .fold(0.0, f64::max)
}

#[test]
fn a_seed_gives_the_same_initial_weights_on_every_device() {
    let _g = serial();
    let cfg = PdtConfig::new(11, 3).with_embed_dim(32).with_n_layer(2);
    let on_cpu = init_seeded(&cpu(), 5, |d| cfg.init(d));
    let on_gpu = init_seeded(&wgpu(), 5, |d| cfg.init(d));
    assert!(on_gpu.devices().iter().all(|d| *d == wgpu()));
    assert_eq!(
        weights_bytes(&on_cpu).unwrap(),
        weights_bytes(&on_gpu).unwrap(),
        "initial weights differ by device"
    );
    let other = init_seeded(&cpu(), 6, |d| cfg.init(d));
    assert_ne!(
        weights_bytes(&on_cpu).unwrap(),
        weights_bytes(&other).unwrap()
    );
}

/// Pre-trains on both devices, then fine-tunes the CPU's pre-trained weights on both (so the
/// fine-tuning comparison starts from one model), and returns the worst relative differences
/// of every logged loss and gradient norm, by name.
fn both_devices(dropout: f64) -> Vec<(&'static str, f64)> {
    let tmp = tempfile::tempdir().unwrap();
    let dir = dataset(tmp.path());
    let cfg = small(dropout);
    let pool = RewardFreeDataset::open(&dir).unwrap();
    let pre = |name: &str, device: &Device| {
        let out = tmp.path().join(name);
        pretrain(
            &pool,
            &cfg,
            Kind::Pretrain,
            &RunOptions::new(&out),
            device,
            &(),
        )
        .unwrap();
        out
    };
    let (pre_cpu, pre_gpu) = (pre("pre-cpu.mpk", &cpu()), pre("pre-gpu.mpk", &wgpu()));

    let data = Dataset::open(&dir).unwrap();
    let start = Checkpoint::read(&pre_cpu).unwrap();
    let tune = |name: &str, device: &Device| {
        let out = tmp.path().join(name);
        let init = Some((&start, pre_cpu.as_path()));
        finetune(&data, init, &cfg, &RunOptions::new(&out), device, &()).unwrap();
        out
    };
    let (ft_cpu, ft_gpu) = (tune("ft-cpu.mpk", &cpu()), tune("ft-gpu.mpk", &wgpu()));
    vec![
        (
            "pretrain loss_action",
            worst(&pre_cpu, &pre_gpu, "loss_action"),
        ),
        ("pretrain grad_norm", worst(&pre_cpu, &pre_gpu, "grad_norm")),
        (
            "finetune loss_action",
            worst(&ft_cpu, &ft_gpu, "loss_action"),
        ),
        ("finetune loss_rtg", worst(&ft_cpu, &ft_gpu, "loss_rtg")),
        ("finetune grad_norm", worst(&ft_cpu, &ft_gpu, "grad_norm")),
    ]
}

fn assert_within(diffs: &[(&str, f64)], tolerance: f64) {
    eprintln!("worst relative differences, wgpu vs cpu: {diffs:?}");
    let over: Vec<_> = diffs.iter().filter(|(_, d)| *d > tolerance).collect();
    assert!(
        over.is_empty(),
        "wgpu left the CPU's run by more than {tolerance:e} (relative): {over:?}; all: {diffs:?}"
    );
}

#[test]
fn without_dropout_wgpu_tracks_the_cpus_losses_for_twenty_steps() {
    let _g = serial();
    assert_within(&both_devices(0.0), 1e-4);
}

#[test]
fn with_dropout_the_masks_are_the_same_and_so_are_the_runs() {
    let _g = serial();
    assert_within(&both_devices(0.1), 1e-4);
}
