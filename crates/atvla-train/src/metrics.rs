//! `metrics.jsonl`: one JSON object per logged update, appended and flushed as it happens, so a
//! killed run loses no line it had written; a resume drops the lines past its checkpoint (and a
//! line cut by the kill) before appending, so the file reads as one uninterrupted run.

use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Result, TrainError};

/// One logged update.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    pub step: u64,
    /// Mean flow-matching loss of the update's micro-batches.
    pub loss: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    pub lr: f64,
    /// Fractional epoch reached (samples handed out / epoch length).
    pub epoch: f64,
    /// Samples handed out so far.
    pub samples: u64,
    /// Wall time of this update.
    pub step_s: f64,
    pub samples_per_s: f64,
    /// `L_ag` (eq. ag-loss), when the run trains it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ag_loss: Option<f64>,
    /// `L_cp` (the box loss), when the run trains it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cp_loss: Option<f64>,
    /// The crop-grounding term (eq. ag-loss over the crop's patches), when the run trains it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ag_crop_loss: Option<f64>,
    /// Where this update's crops came from (eq. crop-curriculum), when the run has crops.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub crops: Option<crate::crops::CropCounts>,
    /// The process's resident set after the update ([`Resident`]; Linux), so growth across
    /// steps shows in the file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rss_bytes: Option<u64>,
    /// The process's peak resident set so far as the kernel reports it (`VmHWM`; Linux).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub peak_rss_bytes: Option<u64>,
}

/// This process's resident set as the kernel reports it, from one read of `/proc/self/status`
/// (so `peak_rss_bytes ≥ rss_bytes`); `None` off Linux.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Resident {
    /// `VmRSS`.
    pub rss_bytes: u64,
    /// `VmHWM`: the kernel's high-water mark. It is `max(recorded mark, VmRSS)` and the mark is
    /// updated lazily, so two reads are not guaranteed to be ordered.
    pub peak_rss_bytes: u64,
}

/// See [`Resident`].
pub fn resident() -> Option<Resident> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    Some(Resident {
        rss_bytes: status_bytes(&s, "VmRSS:")?,
        peak_rss_bytes: status_bytes(&s, "VmHWM:")?,
    })
}

/// The peak resident set of this process so far (`VmHWM`); `None` off Linux.
pub fn peak_rss_bytes() -> Option<u64> {
    resident().map(|r| r.peak_rss_bytes)
}

/// A `kB` field of `/proc/self/status`, in bytes.
fn status_bytes(status: &str, key: &str) -> Option<u64> {
    let line = status.lines().find(|l| l.starts_with(key))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// Reads every complete record of `path` (none if the file does not exist). A last line cut by
/// a kill is skipped; a malformed line elsewhere is an error naming it.
pub fn read(path: &Path) -> Result<Vec<Record>> {
    let f = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(TrainError::io(path, e)),
    };
    let lines: Vec<String> = std::io::BufReader::new(f)
        .lines()
        .collect::<std::io::Result<_>>()
        .map_err(|e| TrainError::io(path, e))?;
    let mut out = Vec::with_capacity(lines.len());
    for (i, l) in lines.iter().enumerate() {
        if l.trim().is_empty() {
            continue;
        }
        match serde_json::from_str(l) {
            Ok(r) => out.push(r),
            Err(_) if i + 1 == lines.len() => {}
            Err(e) => {
                return Err(TrainError::file(
                    path,
                    format!("line {}: not a metrics record: {e}", i + 1),
                ))
            }
        }
    }
    Ok(out)
}

/// The run's metrics file, open for appending.
pub struct MetricsLog {
    path: PathBuf,
    file: std::fs::File,
}

impl MetricsLog {
    /// A fresh file (`keep_through = None`) or the existing one cut back to the records of
    /// steps `≤ keep_through` (a resume from that step).
    pub fn open(path: &Path, keep_through: Option<u64>) -> Result<Self> {
        let kept = match keep_through {
            Some(s) => read(path)?.into_iter().filter(|r| r.step <= s).collect(),
            None => Vec::new(),
        };
        let mut text = String::new();
        for r in &kept {
            text.push_str(
                &serde_json::to_string(r).map_err(|e| TrainError::Config(e.to_string()))?,
            );
            text.push('\n');
        }
        // Rewritten through a temporary file: a kill here leaves the old file or the new one.
        let tmp = path.with_extension("jsonl.tmp");
        crate::state::write_synced(&tmp, text.as_bytes())?;
        std::fs::rename(&tmp, path).map_err(|e| TrainError::io(path, e))?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(|e| TrainError::io(path, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            file,
        })
    }

    pub fn append(&mut self, r: &Record) -> Result<()> {
        let mut line = serde_json::to_string(r).map_err(|e| TrainError::Config(e.to_string()))?;
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .and_then(|_| self.file.flush())
            .map_err(|e| TrainError::io(&self.path, e))
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(step: u64) -> Record {
        Record {
            step,
            loss: 1.0 / step as f64,
            grad_norm: 0.5,
            lr: 1e-4,
            epoch: 0.1,
            samples: step * 4,
            step_s: 0.2,
            samples_per_s: 20.0,
            ag_loss: None,
            cp_loss: None,
            ag_crop_loss: None,
            crops: None,
            rss_bytes: Some(1 << 20),
            peak_rss_bytes: Some(2 << 20),
        }
    }

    #[test]
    fn resident_set_is_read_and_old_records_parse_without_it() {
        if cfg!(target_os = "linux") {
            let r = resident().unwrap();
            assert!(r.rss_bytes > 0 && r.peak_rss_bytes >= r.rss_bytes, "{r:?}");
            // 64 MiB touched page by page is resident while alive, whatever other tests free
            // meanwhile (a unit slip, kB read as bytes, would fail this).
            let big = std::hint::black_box(vec![1u8; 64 << 20]);
            let after = resident().unwrap();
            assert!(after.rss_bytes >= 64 << 20, "{r:?} -> {after:?}");
            assert!(after.peak_rss_bytes >= after.rss_bytes, "{after:?}");
            drop(big);
        }
        let old = r#"{"step":3,"loss":0.5,"grad_norm":0.1,"lr":0.001,"epoch":0.2,"samples":12,"step_s":0.3,"samples_per_s":13.3}"#;
        let r: Record = serde_json::from_str(old).unwrap();
        assert_eq!((r.rss_bytes, r.peak_rss_bytes), (None, None));
        let line = serde_json::to_string(&rec(2)).unwrap();
        assert!(line.contains("\"rss_bytes\":1048576"), "{line}");
        assert!(line.contains("\"peak_rss_bytes\":2097152"), "{line}");
    }

    #[test]
    fn resume_cuts_back_and_a_torn_last_line_is_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.jsonl");
        let mut log = MetricsLog::open(&p, None).unwrap();
        for s in 1..=5 {
            log.append(&rec(s)).unwrap();
        }
        drop(log);
        // A kill in the middle of a line.
        let mut f = std::fs::OpenOptions::new().append(true).open(&p).unwrap();
        f.write_all(br#"{"step": 6, "lo"#).unwrap();
        drop(f);
        assert_eq!(read(&p).unwrap().len(), 5);
        let mut log = MetricsLog::open(&p, Some(3)).unwrap();
        log.append(&rec(4)).unwrap();
        let r = read(&p).unwrap();
        assert_eq!(r.iter().map(|r| r.step).collect::<Vec<_>>(), [1, 2, 3, 4]);
        assert_eq!(r[3], rec(4));
        // A malformed line that is not the last is an error naming it.
        std::fs::write(&p, "{\"bad\": 1}\n{\"step\": 1}\n").unwrap();
        assert!(read(&p).unwrap_err().to_string().contains("line 1"));
    }
}
