//! MP4 frames through Debian's `ffmpeg` binary (installed by `scripts/setup-system.sh`; it
//! links libdav1d for LeRobot's default AV1). A span is decoded in one run: ffmpeg seeks to the
//! preceding keyframe and decodes forward, as LeRobot's PyAV path does, and `-copyts` keeps the
//! file's own timestamps so the nearest frame can be matched to each query (LeRobot's
//! `decode_video_frames`: nearest frame, `FrameTimestampError` beyond `tolerance_s`). Each run
//! costs a process start (~0.1 s), so the dataset caches decoded episode spans.
//! On the fixtures the RGB24 conversion equals PyAV's bit for bit; the parity tests allow 1/255.

use std::io::Read;
use std::path::Path;
use std::process::{Command, Stdio};

use crate::error::{DatasetError, Result};
use atvla_types::RgbImage;

/// The decoded frames of one stretch of a video file, with their timestamps (seconds).
pub struct DecodedSpan {
    pub frames: Vec<RgbImage>,
    pub pts: Vec<f64>,
}

impl DecodedSpan {
    pub fn bytes(&self) -> usize {
        self.frames.iter().map(|f| f.data.len()).sum()
    }
}

/// Decodes every frame with a timestamp in `[from, to)` (an episode's span in the file): one
/// ffmpeg run per span, which a cache then serves every frame of the episode from.
pub fn decode_span(
    path: &Path,
    key: &str,
    episode: i64,
    (from, to): (f64, f64),
    fps: f64,
    hw: (usize, usize),
) -> Result<DecodedSpan> {
    if !path.is_file() {
        return Err(DatasetError::MissingVideo {
            path: path.to_owned(),
            key: key.to_owned(),
            episode,
        });
    }
    // Half a frame early so the first frame is inside the range; one spare frame at the end.
    let start = (from - 0.5 / fps).max(0.0);
    let count = ((to - start) * fps).ceil() as usize + 1;
    let (frames, pts) = run_ffmpeg(path, start, count, hw)?;
    Ok(DecodedSpan { frames, pts })
}

/// The frames nearest to `times` (LeRobot's `decode_video_frames`: nearest decoded frame,
/// `FrameTimestampError` when it is `tolerance_s` or further away).
pub fn pick_frames(
    span: &DecodedSpan,
    path: &Path,
    key: &str,
    episode: i64,
    times: &[f64],
    tolerance_s: f64,
) -> Result<Vec<RgbImage>> {
    times
        .iter()
        .map(|&t| {
            let best = span
                .pts
                .iter()
                .enumerate()
                .map(|(i, &p)| (i, (p - t).abs()))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            match best {
                Some((i, d)) if d < tolerance_s => Ok(span.frames[i].clone()),
                other => Err(DatasetError::FrameTimestamp {
                    path: path.to_owned(),
                    key: key.to_owned(),
                    episode,
                    query: t,
                    nearest: other.map(|(i, _)| span.pts[i]).unwrap_or(f64::NAN),
                    tolerance_s,
                }),
            }
        })
        .collect()
}

fn run_ffmpeg(
    path: &Path,
    start: f64,
    count: usize,
    (height, width): (usize, usize),
) -> Result<(Vec<RgbImage>, Vec<f64>)> {
    let verr = |msg: String| DatasetError::Video {
        path: path.to_owned(),
        msg,
    };
    let mut child = Command::new("ffmpeg")
        .args(["-hide_banner", "-nostdin", "-loglevel", "info", "-ss", &format!("{start:.6}"), "-copyts", "-i"])
        .arg(path)
        .args(["-frames:v", &count.to_string(), "-vf", "showinfo", "-fps_mode", "passthrough"])
        .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "pipe:1"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| {
            verr(format!(
                "cannot run `ffmpeg` ({e}); install it with scripts/setup-system.sh (Debian package `ffmpeg`)"
            ))
        })?;
    let mut stderr = child
        .stderr
        .take()
        .ok_or_else(|| verr("no stderr pipe".into()))?;
    // Drain stderr on a thread so a chatty ffmpeg cannot block on a full pipe.
    let err_thread = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stderr.read_to_string(&mut s);
        s
    });
    let mut raw = Vec::new();
    if let Some(mut out) = child.stdout.take() {
        out.read_to_end(&mut raw)
            .map_err(|e| verr(format!("reading frames: {e}")))?;
    }
    let status = child.wait().map_err(|e| verr(e.to_string()))?;
    let log = err_thread.join().unwrap_or_default();
    if !status.success() {
        let tail: Vec<&str> = log.lines().rev().take(3).collect();
        return Err(verr(format!(
            "exit {status}: {}",
            tail.into_iter().rev().collect::<Vec<_>>().join(" | ")
        )));
    }
    let frame_bytes = height * width * 3;
    if raw.len() % frame_bytes != 0 {
        return Err(verr(format!("{} bytes of RGB is not a whole number of {width}x{height} frames (size differs from info.json?)", raw.len())));
    }
    let n = raw.len() / frame_bytes;
    // showinfo may log one frame more than was written; the first n are the written ones.
    let pts: Vec<f64> = log
        .lines()
        .filter(|l| l.contains("Parsed_showinfo") && l.contains("pts_time:"))
        .filter_map(|l| {
            l.split("pts_time:")
                .nth(1)?
                .split_whitespace()
                .next()?
                .parse()
                .ok()
        })
        .take(n)
        .collect();
    if pts.len() != n {
        return Err(verr(format!(
            "{n} frames decoded but {} timestamps reported",
            pts.len()
        )));
    }
    let frames = raw
        .chunks_exact(frame_bytes)
        .map(|c| RgbImage {
            height,
            width,
            data: c.to_vec(),
        })
        .collect();
    Ok((frames, pts))
}
