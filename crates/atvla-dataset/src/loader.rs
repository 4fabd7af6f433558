//! A sample loader that keeps up with training: samples are built on worker threads into a
//! bounded queue and handed out in a deterministic order (a seeded shuffle per epoch), so the
//! stream depends only on (seed, position), never on thread timing; the position can be saved
//! and restored for a bit-exact resume. `episode_split` holds out whole episodes for the gate's
//! calibration set, so no frame of a calibration episode is trained on.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;

use crate::dataset::{LeRobotDataset, Sample, SampleSpec};
use crate::error::{DatasetError, Result};

/// SplitMix64: a tiny generator with a fixed definition, so shuffles never change with a
/// dependency's version.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `0..n` (Lemire's multiply-shift; the bias is below 2⁻³² for n < 2³²).
    fn below(&mut self, n: usize) -> usize {
        ((self.next() as u128 * n as u128) >> 64) as usize
    }
}

/// Fisher–Yates shuffle of `v` from `seed`.
pub fn shuffle<T>(v: &mut [T], seed: u64) {
    let mut r = SplitMix64(seed);
    for i in (1..v.len()).rev() {
        v.swap(i, r.below(i + 1));
    }
}

/// The order of epoch `epoch`: `indices` shuffled with a seed derived from (seed, epoch), or as
/// given when `shuffle` is off.
pub fn epoch_order(indices: &[usize], seed: u64, epoch: u64, shuffled: bool) -> Vec<usize> {
    let mut v = indices.to_vec();
    if shuffled {
        shuffle(
            &mut v,
            SplitMix64(seed ^ epoch.wrapping_mul(0xA24B_AED4_963E_E407)).next(),
        );
    }
    v
}

/// Row indices of a train / calibration split that shares no episode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Split {
    pub train_episodes: Vec<i64>,
    pub calibration_episodes: Vec<i64>,
    pub train: Vec<usize>,
    pub calibration: Vec<usize>,
}

/// Holds out `round(fraction · episodes)` whole episodes (at least one when `fraction > 0` and
/// at least one stays for training), chosen by a seeded shuffle of the episode list.
pub fn episode_split(ds: &LeRobotDataset, calibration_fraction: f64, seed: u64) -> Result<Split> {
    if !(0.0..1.0).contains(&calibration_fraction) {
        return Err(DatasetError::Invalid(format!(
            "calibration fraction {calibration_fraction} is not in [0, 1)"
        )));
    }
    let mut eps: Vec<i64> = ds.episodes.iter().map(|e| e.episode_index).collect();
    shuffle(&mut eps, seed);
    let n = eps.len();
    let mut k = (calibration_fraction * n as f64).round() as usize;
    if calibration_fraction > 0.0 {
        k = k.max(1);
    }
    if k >= n && calibration_fraction > 0.0 {
        return Err(DatasetError::Invalid(format!(
            "{n} episodes cannot be split with a calibration fraction of {calibration_fraction}"
        )));
    }
    let mut calibration_episodes = eps[..k].to_vec();
    let mut train_episodes = eps[k..].to_vec();
    calibration_episodes.sort_unstable();
    train_episodes.sort_unstable();
    let rows = |list: &[i64]| -> Result<Vec<usize>> {
        let mut out = Vec::new();
        for &e in list {
            let ep = ds.episode(e)?;
            out.extend(ep.from as usize..ep.to as usize);
        }
        Ok(out)
    };
    Ok(Split {
        train: rows(&train_episodes)?,
        calibration: rows(&calibration_episodes)?,
        train_episodes,
        calibration_episodes,
    })
}

#[derive(Debug, Clone)]
pub struct LoaderConfig {
    pub spec: SampleSpec,
    /// Threads building samples (at least 1).
    pub workers: usize,
    /// Finished samples held ahead of the consumer (at least 1).
    pub queue: usize,
    pub seed: u64,
    pub shuffle: bool,
}

/// Where the stream stands: the next sample handed out is `order(epoch)[position]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct LoaderState {
    pub epoch: u64,
    pub position: usize,
}

/// An endless stream of samples over `indices`, epoch after epoch: `T` is what each sample
/// becomes in the worker that loaded it (the sample itself for [`Loader::new`]; a training
/// row for [`Loader::mapped`], so decoding, resizing and tokenising overlap the consumer).
pub struct Loader<T = Result<Sample>> {
    rx: Option<Receiver<(u64, T)>>,
    pending: BTreeMap<u64, T>,
    next: u64,
    /// `next`, shared with the workers so none runs more than `window` samples ahead.
    consumed: Arc<AtomicU64>,
    len: usize,
    stop: Arc<AtomicBool>,
    workers: Vec<JoinHandle<()>>,
}

impl Loader {
    /// Starts the workers at `start` (`LoaderState::default()` for a fresh run).
    pub fn new(
        ds: Arc<LeRobotDataset>,
        indices: Vec<usize>,
        cfg: LoaderConfig,
        start: LoaderState,
    ) -> Result<Self> {
        Self::mapped(ds, indices, cfg, start, |s| s)
    }
}

impl<T: Send + 'static> Loader<T> {
    /// [`Loader::new`] with `map` applied to each sample (or its load error) in the worker
    /// that loaded it. The order handed out is the same: `map` sees sample `k` exactly once.
    pub fn mapped<F>(
        ds: Arc<LeRobotDataset>,
        indices: Vec<usize>,
        cfg: LoaderConfig,
        start: LoaderState,
        map: F,
    ) -> Result<Self>
    where
        F: Fn(Result<Sample>) -> T + Send + Sync + 'static,
    {
        let map = Arc::new(map);
        let len = indices.len();
        if len == 0 {
            return Err(DatasetError::Invalid(
                "the loader has no samples to load".into(),
            ));
        }
        if start.position >= len {
            return Err(DatasetError::Invalid(format!(
                "resume position {} is past the epoch of {len} samples",
                start.position
            )));
        }
        if let Some(&bad) = indices.iter().find(|&&i| i >= ds.len()) {
            return Err(DatasetError::IndexOutOfRange {
                index: bad,
                len: ds.len(),
            });
        }
        let first = start.epoch * len as u64 + start.position as u64;
        let counter = Arc::new(AtomicU64::new(first));
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = sync_channel(cfg.queue.max(1));
        let indices = Arc::new(indices);
        let consumed = Arc::new(AtomicU64::new(first));
        // Samples finished out of order wait in `pending`; the window bounds them as the channel
        // bounds the in-order ones, so a slow sample cannot let the others pile up.
        let window = (cfg.queue.max(1) + cfg.workers.max(1)) as u64;
        let workers = (0..cfg.workers.max(1))
            .map(|_| {
                let (ds, indices, counter, stop, tx, cfg) = (
                    ds.clone(),
                    indices.clone(),
                    counter.clone(),
                    stop.clone(),
                    tx.clone(),
                    cfg.clone(),
                );
                let (consumed, map) = (consumed.clone(), map.clone());
                std::thread::spawn(move || {
                    yield_to_training();
                    // Each worker caches the order of the epoch it is in.
                    let mut cached: Option<(u64, Vec<usize>)> = None;
                    while !stop.load(Ordering::Relaxed) {
                        let k = counter.fetch_add(1, Ordering::Relaxed);
                        while k >= consumed.load(Ordering::Acquire) + window {
                            if stop.load(Ordering::Relaxed) {
                                return;
                            }
                            std::thread::sleep(std::time::Duration::from_micros(200));
                        }
                        let (epoch, pos) = (k / len as u64, (k % len as u64) as usize);
                        if cached.as_ref().is_none_or(|(e, _)| *e != epoch) {
                            cached =
                                Some((epoch, epoch_order(&indices, cfg.seed, epoch, cfg.shuffle)));
                        }
                        let idx = cached.as_ref().map(|(_, o)| o[pos]).unwrap_or(0);
                        if tx.send((k, map(ds.get(idx, &cfg.spec)))).is_err() {
                            break;
                        }
                    }
                })
            })
            .collect();
        Ok(Self {
            rx: Some(rx),
            pending: BTreeMap::new(),
            next: first,
            consumed,
            len,
            stop,
            workers,
        })
    }

    /// The position of the next sample `next()` returns; save it to resume there.
    pub fn state(&self) -> LoaderState {
        LoaderState {
            epoch: self.next / self.len as u64,
            position: (self.next % self.len as u64) as usize,
        }
    }
}

impl<T> Iterator for Loader<T> {
    type Item = T;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(s) = self.pending.remove(&self.next) {
                self.next += 1;
                self.consumed.store(self.next, Ordering::Release);
                return Some(s);
            }
            let (k, s) = self.rx.as_ref()?.recv().ok()?;
            self.pending.insert(k, s);
        }
    }
}

impl<T> Drop for Loader<T> {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Dropping the receiver wakes workers blocked on a full queue.
        self.rx = None;
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

/// Nice value of the loader's workers (`yield_to_training`).
pub const WORKER_NICE: i32 = 10;

/// Lowers the calling worker's scheduling priority to nice [`WORKER_NICE`] (Linux), so that on
/// a machine whose cores the training threads keep busy the loader runs in their gaps (the
/// optimiser's update, the wait for the slower row shard) instead of preempting them: a
/// preempted shard holds up the whole step. When the queue runs dry the training threads wait
/// for it, the cores fall idle and the workers run at full speed, so the loader still keeps up;
/// with cores to spare the priority changes nothing. Best effort: a refusal is ignored.
fn yield_to_training() {
    #[cfg(target_os = "linux")]
    // SAFETY: plain system calls on the calling thread's own id.
    unsafe {
        let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
        libc::setpriority(libc::PRIO_PROCESS, tid, WORKER_NICE);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shuffle_is_a_fixed_permutation() {
        let a = epoch_order(&(0..50).collect::<Vec<_>>(), 7, 0, true);
        let mut sorted = a.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, (0..50).collect::<Vec<_>>());
        assert_eq!(a, epoch_order(&(0..50).collect::<Vec<_>>(), 7, 0, true));
        assert_ne!(a, epoch_order(&(0..50).collect::<Vec<_>>(), 7, 1, true));
        assert_ne!(a, epoch_order(&(0..50).collect::<Vec<_>>(), 8, 0, true));
        assert_eq!(epoch_order(&[3, 1, 2], 7, 0, false), vec![3, 1, 2]);
    }
}
