//! The loader: deterministic order from the seed whatever the thread count, every epoch a
//! permutation, resume from a saved position continues the same stream, and the calibration
//! split shares no episode with training.

use std::collections::BTreeSet;
use std::path::PathBuf;
use std::sync::Arc;

use atvla_dataset::loader::{episode_split, Loader, LoaderConfig, LoaderState};
use atvla_dataset::{LeRobotDataset, SampleSpec};

fn dataset() -> Arc<LeRobotDataset> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/v30_images");
    Arc::new(LeRobotDataset::open(p).unwrap())
}

fn cfg(ds: &LeRobotDataset, workers: usize, seed: u64) -> LoaderConfig {
    LoaderConfig {
        spec: SampleSpec::action_chunk("action", 10, ds.fps()),
        workers,
        queue: 4,
        seed,
        shuffle: true,
    }
}

fn take(l: &mut Loader, n: usize) -> Vec<i64> {
    (0..n).map(|_| l.next().unwrap().unwrap().index).collect()
}

#[test]
fn order_depends_on_seed_not_threads() {
    let ds = dataset();
    let all: Vec<usize> = (0..ds.len()).collect();
    let one = take(
        &mut Loader::new(
            ds.clone(),
            all.clone(),
            cfg(&ds, 1, 3),
            LoaderState::default(),
        )
        .unwrap(),
        70,
    );
    let three = take(
        &mut Loader::new(
            ds.clone(),
            all.clone(),
            cfg(&ds, 3, 3),
            LoaderState::default(),
        )
        .unwrap(),
        70,
    );
    assert_eq!(one, three);
    let other = take(
        &mut Loader::new(ds.clone(), all, cfg(&ds, 2, 4), LoaderState::default()).unwrap(),
        70,
    );
    assert_ne!(one, other);
    // Each epoch is a permutation of the indices, and the two epochs differ.
    for epoch in one.chunks(35) {
        assert_eq!(
            epoch.iter().copied().collect::<BTreeSet<_>>(),
            (0..35).collect()
        );
    }
    assert_ne!(one[..35], one[35..]);
}

#[test]
fn resume_continues_the_same_stream() {
    let ds = dataset();
    let all: Vec<usize> = (0..ds.len()).collect();
    let full = take(
        &mut Loader::new(
            ds.clone(),
            all.clone(),
            cfg(&ds, 2, 9),
            LoaderState::default(),
        )
        .unwrap(),
        80,
    );
    let mut first = Loader::new(
        ds.clone(),
        all.clone(),
        cfg(&ds, 2, 9),
        LoaderState::default(),
    )
    .unwrap();
    let head = take(&mut first, 47);
    let state = first.state();
    assert_eq!(
        state,
        LoaderState {
            epoch: 1,
            position: 12
        }
    );
    drop(first);
    let json = serde_json::to_string(&state).unwrap();
    let state: LoaderState = serde_json::from_str(&json).unwrap();
    let tail = take(
        &mut Loader::new(ds.clone(), all, cfg(&ds, 3, 9), state).unwrap(),
        33,
    );
    assert_eq!([head, tail].concat(), full);
}

#[test]
fn calibration_split_is_episode_disjoint() {
    let ds = dataset();
    let s = episode_split(&ds, 0.34, 1).unwrap();
    assert_eq!(s.calibration_episodes.len(), 1);
    assert_eq!(s.train_episodes.len(), 2);
    let train: BTreeSet<i64> = s.train.iter().map(|&r| ds.episode_index[r]).collect();
    let calib: BTreeSet<i64> = s.calibration.iter().map(|&r| ds.episode_index[r]).collect();
    assert!(train.is_disjoint(&calib));
    assert_eq!(s.train.len() + s.calibration.len(), ds.len());
    assert_eq!(
        s,
        episode_split(&ds, 0.34, 1).unwrap(),
        "same seed, same split"
    );
    assert!(episode_split(&ds, 1.0, 1).is_err());
    // The loader over the training rows never yields a calibration frame.
    let mut l = Loader::new(
        ds.clone(),
        s.train.clone(),
        cfg(&ds, 2, 0),
        LoaderState::default(),
    )
    .unwrap();
    for _ in 0..2 * s.train.len() {
        assert!(!calib.contains(&l.next().unwrap().unwrap().episode_index));
    }
}

/// `Loader::mapped` hands out `map(sample)` in the order `Loader::new` hands out the samples,
/// from a resumed position too, with the map run once per sample on the workers.
#[test]
fn mapped_keeps_the_order_and_maps_each_sample_once() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let ds = dataset();
    let all: Vec<usize> = (0..ds.len()).collect();
    let start = LoaderState {
        epoch: 1,
        position: 5,
    };
    let plain = take(
        &mut Loader::new(ds.clone(), all.clone(), cfg(&ds, 1, 9), start).unwrap(),
        60,
    );
    let calls = Arc::new(AtomicUsize::new(0));
    let seen = calls.clone();
    let main = std::thread::current().id();
    let mut mapped = Loader::mapped(ds.clone(), all, cfg(&ds, 3, 9), start, move |s| {
        seen.fetch_add(1, Ordering::Relaxed);
        let s = s.unwrap();
        (s.index * 10, std::thread::current().id() != main)
    })
    .unwrap();
    let got: Vec<(i64, bool)> = (0..60).map(|_| mapped.next().unwrap()).collect();
    assert_eq!(
        got.iter().map(|g| g.0).collect::<Vec<_>>(),
        plain.iter().map(|i| i * 10).collect::<Vec<_>>()
    );
    assert!(
        got.iter().all(|g| g.1),
        "the map ran on the consumer's thread"
    );
    drop(mapped);
    // Each handed-out sample was mapped once; the workers may have mapped a bounded few ahead.
    let n = calls.load(Ordering::Relaxed);
    assert!((60..=60 + 4 + 3).contains(&n), "{n} calls");
}
