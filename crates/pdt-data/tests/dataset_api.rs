//! The Dataset API end to end: a D4RL-layout file written with `write_d4rl`, converted, and
//! loaded back (h5py-written fixtures are covered by tests/py).

use std::path::Path;

use pdt_data::{D4rlFile, DataError, Dataset, EnvId, RewardFreeDataset, Subset, synthetic};

fn fixture(seed: u32) -> D4rlFile {
    synthetic::d4rl_like(60, 4, 2, seed)
}

fn converted(dir: &Path, name: &str, data: &D4rlFile, shard_bytes: u64) -> std::path::PathBuf {
    synthetic::write_dataset(dir, name, data, EnvId::Hopper, shard_bytes).unwrap()
}

#[test]
fn trajectories_come_back_in_order_across_shards() {
    let tmp = tempfile::tempdir().unwrap();
    let src = fixture(0);
    // Small shards, so the dataset spans several files.
    let dir = converted(tmp.path(), "many-shards", &src, 2_000);
    let data = Dataset::open(&dir).unwrap();
    assert!(
        data.manifest().shards.len() > 3,
        "{:?}",
        data.manifest().shards.len()
    );
    assert_eq!(data.len(), 60);
    assert_eq!(data.steps().observations, src.steps.observations);
    assert_eq!(data.steps().infos, src.steps.infos);
    assert!(data.get(59).unwrap().steps.truncated);
    assert!(!data.get(58).unwrap().steps.truncated);
    assert!(data.get(60).is_none());
    let total: f64 = data.iter().map(|t| t.total_return()).sum();
    let want: f64 = src.rewards.iter().map(|&r| f64::from(r)).sum();
    assert!((total - want).abs() < 1e-6);
    assert_eq!(data.content_sha256(), data.manifest().content_sha256);
}

#[test]
fn shards_written_beside_the_encoding_are_the_same_bytes_at_any_thread_count() {
    // Shards are compressed and flushed on the pool while later trajectories are encoded; a
    // one-thread pool writes them in its waits. Many small shards, so writes overlap.
    let tmp = tempfile::tempdir().unwrap();
    let src = fixture(3);
    let files = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        // The same file name (the manifest and shards record it), in its own directory.
        let root = tmp.path().join(format!("threads-{threads}"));
        std::fs::create_dir(&root).unwrap();
        let dir = pool.install(|| converted(&root, "same", &src, 1_500));
        let mut files: Vec<(String, Vec<u8>)> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| {
                let e = e.unwrap();
                let bytes = std::fs::read(e.path()).unwrap();
                (e.file_name().to_string_lossy().into_owned(), bytes)
            })
            .collect();
        files.sort();
        files
    };
    let one = files(1);
    assert!(one.len() > 6, "{} files", one.len());
    assert_eq!(one, files(3));
    let data = Dataset::open(tmp.path().join("threads-1/same")).unwrap();
    assert_eq!(data.steps().observations, src.steps.observations);
}

#[test]
fn random_access_returns_the_trajectory_at_its_offset() {
    let tmp = tempfile::tempdir().unwrap();
    let src = fixture(1);
    let data = Dataset::open(converted(tmp.path(), "ra", &src, 3_000)).unwrap();
    let mut start = 0;
    let starts: Vec<usize> = data
        .manifest()
        .trajectory_lengths
        .iter()
        .map(|len| {
            start += len;
            start - len
        })
        .collect();
    // Out of order on purpose: access must not depend on iteration.
    for k in (0..data.len()).rev().step_by(3) {
        let t = data.get(k).unwrap();
        let (s, n) = (starts[k], t.len());
        assert_eq!(t.steps.index, k);
        assert_eq!(
            t.steps.observations,
            &src.steps.observations[s * 4..(s + n) * 4]
        );
        assert_eq!(
            t.steps.action(n - 1),
            &src.steps.actions[(s + n - 1) * 2..(s + n) * 2]
        );
        assert_eq!(t.rewards, &src.rewards[s..s + n]);
    }
}

#[test]
fn labelled_subsets_are_seeded_and_uniform_without_replacement() {
    let tmp = tempfile::tempdir().unwrap();
    let data = Dataset::open(converted(tmp.path(), "sub", &fixture(2), 64 << 20)).unwrap();
    let a = data.labelled(Subset::Count(10), 7).unwrap();
    let b = data.labelled(Subset::Count(10), 7).unwrap();
    let c = data.labelled(Subset::Count(10), 8).unwrap();
    assert_eq!(a.indices(), b.indices());
    assert_ne!(a.indices(), c.indices());
    assert_eq!(a.len(), 10);
    assert!(
        a.indices().windows(2).all(|w| w[0] < w[1]),
        "sorted, distinct"
    );
    assert_eq!(data.labelled(Subset::All, 0).unwrap().len(), 60);
    assert!(matches!(
        data.labelled(Subset::Count(61), 0),
        Err(DataError::SubsetTooLarge {
            requested: 61,
            available: 60
        })
    ));
    // Every trajectory gets picked by some seed: the sample covers the dataset.
    let mut seen = [false; 60];
    for seed in 0..200 {
        for &i in data.labelled(Subset::Count(10), seed).unwrap().indices() {
            seen[i] = true;
        }
    }
    assert!(seen.iter().all(|&s| s));
    let (lo, hi) = a.rtg_range();
    assert!(lo <= hi && hi as f64 <= a.max_return() + 1e-3);
}

#[test]
fn reward_free_view_is_the_same_whatever_the_rewards() {
    let tmp = tempfile::tempdir().unwrap();
    let src = fixture(3);
    let mut scrambled = src.clone();
    scrambled.rewards.reverse();
    scrambled
        .rewards
        .iter_mut()
        .for_each(|r| *r = *r * -3.0 + 11.0);
    let a = RewardFreeDataset::open(converted(tmp.path(), "a", &src, 64 << 20)).unwrap();
    let b_dir = converted(tmp.path(), "b", &scrambled, 64 << 20);
    let b = RewardFreeDataset::open(&b_dir).unwrap();
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b.iter()) {
        assert_eq!(x.observations, y.observations);
        assert_eq!(x.actions, y.actions);
        assert_eq!(x.terminals, y.terminals);
    }
    assert_eq!(a.state_mean_std(), b.state_mean_std());
    // The labelled view of the scrambled copy does differ: rewards really were changed.
    let full = Dataset::open(&b_dir).unwrap();
    assert_ne!(
        full.get(0).unwrap().rewards,
        &src.rewards[..full.get(0).unwrap().len()]
    );
    let pool = full.into_reward_free();
    assert_eq!(pool.len(), a.len());
}

#[test]
fn a_tampered_shard_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = converted(tmp.path(), "tamper", &fixture(4), 64 << 20);
    let shard = dir.join("shard-00000.mcap");
    let bytes = std::fs::read(&shard).unwrap();
    std::fs::write(&shard, &bytes[..bytes.len() / 2]).unwrap();
    let err = Dataset::open(&dir).unwrap_err().to_string();
    assert!(err.contains("shard-00000.mcap"), "{err}");
    let err = Dataset::open(tmp.path().join("nothing-here"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("nothing-here"), "{err}");
    let err = Dataset::open(tmp.path()).unwrap_err().to_string();
    assert!(err.contains("not a pdt dataset"), "{err}");
}

/// The shards `just fuzz` found crashing the reader (tests/fixtures/fuzz/shards/: a converted dataset
/// with its shard mutated): a chunk whose inner record claimed 7.8e18 bytes (the MCAP reader
/// allocated it and aborted), one whose record length overflowed a capacity (a panic), a chunk
/// index in the summary whose string claimed 3.7 GB (an abort). Each must be one clear error
/// naming the shard.
#[test]
fn shards_that_crashed_the_reader_are_clean_errors() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fuzz/shards");
    let mut seen = 0;
    for entry in std::fs::read_dir(&root).unwrap() {
        let dir = entry.unwrap().path();
        let err = Dataset::open(&dir)
            .err()
            .unwrap_or_else(|| panic!("{}: opened", dir.display()));
        let msg = err.to_string();
        assert!(msg.contains("shard-00000.mcap"), "{}: {msg}", dir.display());
        seen += 1;
    }
    assert!(seen >= 2);
}

/// The Minari datasets `just fuzz` found crashing the reader (tests/fixtures/fuzz/minari/: one
/// written by the `minari` package, its main_data.hdf5 mutated): HDF5 datasets declaring more
/// values than they hold (an index past the end, a panic, in the reader and then in the
/// shard encoder), and one declaring a shape of 43 TB (the HDF5 reader allocated its fill
/// buffer and aborted). Each must be one clear error naming the file, with nothing written.
#[test]
fn minari_files_that_crashed_the_reader_are_clean_errors() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fuzz/minari");
    let tmp = tempfile::tempdir().unwrap();
    let mut seen = 0;
    for entry in std::fs::read_dir(&root).unwrap() {
        let dir = entry.unwrap().path();
        let out = tmp.path().join("out");
        let opts = pdt_data::ConvertOptions::new(EnvId::Hopper);
        let err = pdt_data::convert(&dir, &out, &opts, &())
            .err()
            .unwrap_or_else(|| panic!("{}: converted", dir.display()));
        assert!(
            err.to_string().contains("main_data.hdf5"),
            "{}: {err}",
            dir.display()
        );
        assert!(!out.exists());
        seen += 1;
    }
    assert!(seen >= 4);
    assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 0);
}

/// The D4RL files `just fuzz` found crashing the reader (tests/fixtures/fuzz/d4rl/: files h5py
/// wrote, mutated): a chunk index that puts a chunk past the end of the file, which HDF5's
/// streaming reader sized its buffer by (3.7 GB: an abort). Each must be one clear error
/// naming the file and the chunk, with nothing written.
#[test]
fn d4rl_files_that_crashed_the_reader_are_clean_errors() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fuzz/d4rl");
    let tmp = tempfile::tempdir().unwrap();
    let mut seen = 0;
    for entry in std::fs::read_dir(&root).unwrap() {
        let file = entry.unwrap().path();
        let out = tmp.path().join("out");
        let opts = pdt_data::ConvertOptions::new(EnvId::Hopper);
        let err = pdt_data::convert(&file, &out, &opts, &())
            .err()
            .unwrap_or_else(|| panic!("{}: converted", file.display()));
        let msg = err.to_string();
        assert!(
            msg.contains(&*file.to_string_lossy()) && msg.contains("past the end of the file"),
            "{}: {msg}",
            file.display()
        );
        assert!(!out.exists());
        seen += 1;
    }
    assert!(seen >= 1);
    assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 0);
}
