//! Online SAC on real MuJoCo: it learns, and a killed run resumes exactly.

use pdt_collect::sac::{self, SacRunConfig};
use pdt_data::Cancel;
use pdt_env::EnvName;

/// The backend RNG that initialises the nets is process-global: runs must not interleave.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// The recipe's run (5,000 random steps, full-size nets), with a short budget, three
/// evaluation episodes (evaluation draws nothing from the training's streams) and frequent saves.
fn small(steps: u64) -> SacRunConfig {
    SacRunConfig {
        steps,
        eval_episodes: 3,
        save_every: 1_000,
        ..SacRunConfig::default()
    }
}

fn halfcheetah() -> EnvName {
    EnvName::parse("halfcheetah").expect("a known env")
}

#[test]
fn sac_learns_to_run_on_halfcheetah() {
    let _g = serial();
    let dir = tempfile::tempdir().expect("a temp dir");
    let env = halfcheetah();
    let t = std::time::Instant::now();
    let run = sac::train(
        env,
        0,
        &small(30_000),
        dir.path(),
        &|_| {},
        &Cancel::default(),
    )
    .expect("a run");
    let untrained = {
        let fresh = pdt_rl::SacLearner::new(
            small(0).sac,
            17,
            6,
            0,
            &pdt_model::DeviceChoice::Cpu.device(true).expect("the CPU"),
        );
        sac::evaluate(env, &fresh.nets.actor.cpu().expect("cpu"), 2, 9).expect("eval")
    };
    // Uniform random actions: D4RL's "random" (about -280 on HalfCheetah).
    let random: Vec<f64> =
        pdt_collect::collect::random_episodes(env, pdt_collect::collect::Size::Episodes(3), 5)
            .expect("random episodes")
            .iter()
            .map(|e| e.iter().map(|t| t.reward).sum())
            .collect();
    let random = random.iter().sum::<f64>() / random.len() as f64;
    let returns: Vec<f64> = run.snapshots.iter().map(|s| s.eval_return).collect();
    eprintln!(
        "{:.1}s: random {random:.0}, untrained {untrained:.0}, snapshots {returns:?}",
        t.elapsed().as_secs_f64()
    );
    assert_eq!(run.env_steps, 30_000);
    assert_eq!(returns.len(), 3);
    let best = run.expert().expect("snapshots").eval_return;
    // SAC on HalfCheetah rises slowly at first (pdt and bench/torch_sac.py alike: near 0 at
    // 10-20k steps, 1,400 at 30k, 2,900 at 60k): a short run must clear random by far and
    // beat the untrained policy's standing still.
    assert!(best > random + 300.0, "best {best} vs random {random}");
    assert!(
        best > untrained + 100.0,
        "best {best} vs untrained {untrained}"
    );

    // The medium: of the snapshots nearest the target, the one whose fresh evaluation is nearest.
    let picked = sac::SacPolicies::pick(&run, env)
        .expect("evaluations")
        .expect("policies");
    assert_eq!(
        picked.expert.env_steps,
        run.expert().expect("snapshots").env_steps
    );
    let target = pdt_collect::collect::medium_target(&run.env, best);
    let fresh = |s: &sac::SacSnapshot| {
        let r = sac::evaluate(
            env,
            &s.actor,
            sac::MEDIUM_EPISODES,
            run.seed ^ sac::MEDIUM_SEED,
        );
        (r.expect("eval") - target).abs()
    };
    let candidates = run.medium_candidates(sac::MEDIUM_CANDIDATES);
    let nearest = candidates
        .iter()
        .map(|s| fresh(s))
        .fold(f64::INFINITY, f64::min);
    assert!(
        candidates
            .iter()
            .any(|s| s.env_steps == picked.medium.env_steps)
    );
    assert_eq!(fresh(&picked.medium), nearest);
}

/// Stopped after an episode (as Ctrl-C or a kill after a save), with a killed leg's unsaved
/// records left in the replay, then run again: the same snapshots, weights and replay as a run
/// never stopped.
#[test]
fn a_stopped_run_resumes_to_the_uninterrupted_result() {
    let _g = serial();
    let env = halfcheetah();
    let mut cfg = small(5_000);
    (cfg.sac.hidden, cfg.random_steps, cfg.eval_every) = (32, 1_000, 2_000);
    let whole = tempfile::tempdir().expect("a temp dir");
    let want = sac::train(env, 3, &cfg, whole.path(), &|_| {}, &Cancel::default()).expect("a run");

    let split = tempfile::tempdir().expect("a temp dir");
    let cancel = Cancel::default();
    let stop_at = |p: &sac::SacProgress| {
        if p.env_steps >= 3_000 {
            cancel.cancel();
        }
    };
    let err = sac::train(env, 3, &cfg, split.path(), &stop_at, &cancel).expect_err("stopped");
    assert!(err.to_string().contains("resume"), "{err}");
    // A killed leg's records past the last save.
    let replay = sac::replay_path(split.path());
    let mut bytes = std::fs::read(&replay).expect("the replay");
    bytes.extend(std::iter::repeat_n(7u8, 1_000));
    std::fs::write(&replay, bytes).expect("write");
    let got = sac::train(env, 3, &cfg, split.path(), &|_| {}, &Cancel::default()).expect("resumed");

    assert_eq!(got.env_steps, want.env_steps);
    assert_eq!(got.snapshots.len(), 3);
    assert_eq!(got.snapshots.len(), want.snapshots.len());
    for (g, w) in got.snapshots.iter().zip(&want.snapshots) {
        assert_eq!((g.env_steps, g.eval_return), (w.env_steps, w.eval_return));
        assert!(g.actor == w.actor, "snapshot at {} differs", g.env_steps);
    }
    assert!(
        std::fs::read(&replay).ok() == std::fs::read(sac::replay_path(whole.path())).ok(),
        "the replays differ"
    );
    // A directory another process is training is refused while it holds the lock.
    let held = std::fs::File::create(split.path().join("lock")).expect("the lock file");
    held.lock().expect("the lock");
    let err =
        sac::train(env, 3, &cfg, split.path(), &|_| {}, &Cancel::default()).expect_err("locked");
    assert!(err.to_string().contains("another pdt process"), "{err}");
    drop(held);
    // Another run's directory is refused, not mixed.
    let mut other = cfg.clone();
    other.sac.hidden = 16;
    let err = sac::train(env, 3, &other, split.path(), &|_| {}, &Cancel::default())
        .expect_err("another config");
    assert!(err.to_string().contains("other settings"), "{err}");
}
