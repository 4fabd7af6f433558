//! Samples per second of `atvla_dataset::loader::Loader` (PI0 samples: an action chunk of
//! `--horizon`, every camera decoded). Run by `scripts/dataset/bench_loader.py` next to
//! LeRobotDataset + torch DataLoader with the same thread count:
//! `cargo run --release -p atvla-dataset --example bench_loader -- DIR WORKERS SAMPLES HORIZON`.
//! Prints one JSON line; the clock starts at the first sample, so thread start-up is excluded.

use std::sync::Arc;
use std::time::Instant;

use atvla_dataset::loader::{Loader, LoaderConfig, LoaderState};
use atvla_dataset::{LeRobotDataset, SampleSpec};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    let [dir, workers, samples, horizon] = a.as_slice() else {
        return Err("usage: bench_loader DIR WORKERS SAMPLES HORIZON".into());
    };
    let (workers, samples, horizon): (usize, usize, usize) =
        (workers.parse()?, samples.parse()?, horizon.parse()?);
    let ds = Arc::new(LeRobotDataset::open(dir)?);
    let spec = SampleSpec::action_chunk("action", horizon, ds.fps());
    let cfg = LoaderConfig {
        spec,
        workers,
        queue: 4 * workers,
        seed: 0,
        shuffle: true,
    };
    let mut loader = Loader::new(
        ds.clone(),
        (0..ds.len()).collect(),
        cfg,
        LoaderState::default(),
    )?;
    loader.next().ok_or("empty loader")??;
    let t = Instant::now();
    let mut pixels = 0usize;
    for _ in 1..samples {
        let s = loader.next().ok_or("loader ended")??;
        pixels += s
            .images
            .values()
            .map(|v| v.iter().map(|f| f.data.len()).sum::<usize>())
            .sum::<usize>();
    }
    let dt = t.elapsed().as_secs_f64();
    println!(
        "{{\"impl\": \"atvla-dataset\", \"workers\": {workers}, \"samples\": {}, \"seconds\": {dt:.4}, \"samples_per_s\": {:.1}, \"bytes\": {pixels}}}",
        samples - 1,
        (samples - 1) as f64 / dt
    );
    Ok(())
}
