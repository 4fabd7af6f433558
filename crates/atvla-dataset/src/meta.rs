//! Tasks and episodes: `meta/tasks.parquet` + `meta/episodes/*/*.parquet` in v3.0,
//! `meta/tasks.jsonl` + `meta/episodes.jsonl` in v2.x (LeRobot's `io_utils.load_tasks`,
//! `load_episodes`; v2.1's `get_episode_data_index` for the frame ranges).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::error::{io_err, DatasetError, Result};
use crate::info::{format_template, Codebase, DatasetInfo, TemplateArg};
use crate::table::{self, ParquetFile};

/// Where one camera's frames of an episode live: `[from_timestamp, to_timestamp)` seconds
/// into the (in v3, shared) MP4 file.
#[derive(Debug, Clone)]
pub struct VideoSpan {
    pub path: PathBuf,
    pub from_timestamp: f64,
    pub to_timestamp: f64,
}

#[derive(Debug, Clone)]
pub struct Episode {
    pub episode_index: i64,
    pub length: usize,
    pub tasks: Vec<String>,
    /// Global row range `[dataset_from_index, dataset_to_index)`.
    pub from: i64,
    pub to: i64,
    /// The data parquet holding the episode's rows.
    pub data_path: PathBuf,
    pub videos: BTreeMap<String, VideoSpan>,
}

/// Task strings by `task_index`.
pub fn read_tasks(root: &Path, info: &DatasetInfo) -> Result<BTreeMap<i64, String>> {
    match info.codebase {
        Codebase::V3 => {
            let path = root.join("meta/tasks.parquet");
            let f = ParquetFile::open(&path)?;
            let b = f.read(&["task_index", "task"], None)?;
            let idx = table::i64_column(&path, &b, "task_index")?;
            let names = table::string_column(&path, &b, "task")?;
            Ok(idx.into_iter().zip(names).collect())
        }
        Codebase::V2 => {
            let path = root.join("meta/tasks.jsonl");
            let mut out = BTreeMap::new();
            for (line, v) in read_jsonl(&path)? {
                let i = v.get("task_index").and_then(Value::as_i64);
                let t = v.get("task").and_then(Value::as_str);
                match (i, t) {
                    (Some(i), Some(t)) => out.insert(i, t.to_owned()),
                    _ => {
                        return Err(DatasetError::Info {
                            path,
                            msg: format!("line {line}: needs `task_index` and `task`"),
                        })
                    }
                };
            }
            Ok(out)
        }
    }
}

pub fn read_episodes(root: &Path, info: &DatasetInfo) -> Result<Vec<Episode>> {
    let eps = match info.codebase {
        Codebase::V3 => read_episodes_v3(root, info)?,
        Codebase::V2 => read_episodes_v2(root, info)?,
    };
    if eps.len() != info.total_episodes {
        return Err(DatasetError::Info {
            path: info.path.clone(),
            msg: format!(
                "total_episodes is {} but the episode metadata lists {}",
                info.total_episodes,
                eps.len()
            ),
        });
    }
    Ok(eps)
}

fn read_episodes_v3(root: &Path, info: &DatasetInfo) -> Result<Vec<Episode>> {
    let dir = root.join("meta/episodes");
    let files = parquet_files_under(&dir)?;
    if files.is_empty() {
        return Err(DatasetError::Info {
            path: dir,
            msg: "no episode parquet files".into(),
        });
    }
    let video_keys = info.video_keys();
    let mut out = Vec::new();
    for path in files {
        let f = ParquetFile::open(&path)?;
        let mut cols: Vec<String> = [
            "episode_index",
            "tasks",
            "length",
            "data/chunk_index",
            "data/file_index",
            "dataset_from_index",
            "dataset_to_index",
        ]
        .map(String::from)
        .to_vec();
        for k in &video_keys {
            for s in [
                "chunk_index",
                "file_index",
                "from_timestamp",
                "to_timestamp",
            ] {
                cols.push(format!("videos/{k}/{s}"));
            }
        }
        let refs: Vec<&str> = cols.iter().map(String::as_str).collect();
        let b = f.read(&refs, None)?;
        let ep = table::i64_column(&path, &b, "episode_index")?;
        let tasks = table::string_list_column(&path, &b, "tasks")?;
        let len = table::i64_column(&path, &b, "length")?;
        let dc = table::i64_column(&path, &b, "data/chunk_index")?;
        let df = table::i64_column(&path, &b, "data/file_index")?;
        let from = table::i64_column(&path, &b, "dataset_from_index")?;
        let to = table::i64_column(&path, &b, "dataset_to_index")?;
        let mut vids = Vec::new();
        for k in &video_keys {
            vids.push((
                k.clone(),
                table::i64_column(&path, &b, &format!("videos/{k}/chunk_index"))?,
                table::i64_column(&path, &b, &format!("videos/{k}/file_index"))?,
                table::f64_column(&path, &b, &format!("videos/{k}/from_timestamp"))?,
                table::f64_column(&path, &b, &format!("videos/{k}/to_timestamp"))?,
            ));
        }
        for i in 0..ep.len() {
            let tpl = |t: &str,
                       extra: Vec<(&str, TemplateArg)>,
                       chunk: i64,
                       file: i64|
             -> Result<PathBuf> {
                let mut vars = vec![
                    ("chunk_index", TemplateArg::Int(chunk)),
                    ("file_index", TemplateArg::Int(file)),
                ];
                vars.extend(extra);
                template_path(root, info, t, &vars)
            };
            let mut videos = BTreeMap::new();
            for (k, c, fi, a, z) in &vids {
                let vp = info.video_path.as_deref().unwrap_or_default();
                let p = tpl(
                    vp,
                    vec![("video_key", TemplateArg::Str(k.clone()))],
                    c[i],
                    fi[i],
                )?;
                videos.insert(
                    k.clone(),
                    VideoSpan {
                        path: p,
                        from_timestamp: a[i],
                        to_timestamp: z[i],
                    },
                );
            }
            if to[i] - from[i] != len[i] {
                return Err(DatasetError::Episode {
                    episode: ep[i],
                    msg: format!(
                        "length {} but dataset_from/to_index span {}..{}",
                        len[i], from[i], to[i]
                    ),
                });
            }
            out.push(Episode {
                episode_index: ep[i],
                length: len[i] as usize,
                tasks: tasks[i].clone(),
                from: from[i],
                to: to[i],
                data_path: tpl(&info.data_path, vec![], dc[i], df[i])?,
                videos,
            });
        }
    }
    out.sort_by_key(|e| e.episode_index);
    Ok(out)
}

fn read_episodes_v2(root: &Path, info: &DatasetInfo) -> Result<Vec<Episode>> {
    let path = root.join("meta/episodes.jsonl");
    let mut rows = Vec::new();
    for (line, v) in read_jsonl(&path)? {
        let ep = v.get("episode_index").and_then(Value::as_i64);
        let len = v.get("length").and_then(Value::as_u64);
        let (Some(ep), Some(len)) = (ep, len) else {
            return Err(DatasetError::Info {
                path,
                msg: format!("line {line}: needs `episode_index` and `length`"),
            });
        };
        let tasks = v
            .get("tasks")
            .and_then(Value::as_array)
            .map(|a| {
                a.iter()
                    .filter_map(|t| t.as_str().map(str::to_owned))
                    .collect()
            })
            .unwrap_or_default();
        rows.push((ep, len as usize, tasks));
    }
    rows.sort_by_key(|r| r.0);
    let mut out = Vec::new();
    let mut from = 0i64;
    for (ep, len, tasks) in rows {
        let chunk = ep / info.chunks_size.max(1) as i64;
        // One v2.1 dataset writes `{chunk_index}` where the spec has `{episode_chunk}`: offer both.
        let base = vec![
            ("episode_chunk", TemplateArg::Int(chunk)),
            ("chunk_index", TemplateArg::Int(chunk)),
            ("episode_index", TemplateArg::Int(ep)),
        ];
        let expand = |t: &str, extra: Option<(&'static str, TemplateArg)>| -> Result<PathBuf> {
            let mut vars = base.clone();
            vars.extend(extra);
            template_path(root, info, t, &vars)
        };
        let mut videos = BTreeMap::new();
        for k in info.video_keys() {
            let vp = info.video_path.as_deref().unwrap_or_default();
            let p = expand(vp, Some(("video_key", TemplateArg::Str(k.clone()))))?;
            // v2.x: one file per episode, timestamps from 0.
            videos.insert(
                k,
                VideoSpan {
                    path: p,
                    from_timestamp: 0.0,
                    to_timestamp: len as f64 / info.fps,
                },
            );
        }
        out.push(Episode {
            episode_index: ep,
            length: len,
            tasks,
            from,
            to: from + len as i64,
            data_path: expand(&info.data_path, None)?,
            videos,
        });
        from += len as i64;
    }
    Ok(out)
}

/// A file path from one of `info.json`'s templates, relative to the dataset root; a template the
/// variables cannot fill names `info.json`.
fn template_path(
    root: &Path,
    info: &DatasetInfo,
    template: &str,
    vars: &[(&str, TemplateArg)],
) -> Result<PathBuf> {
    format_template(template, vars)
        .map(|p| root.join(p))
        .map_err(|msg| DatasetError::Info {
            path: info.path.clone(),
            msg,
        })
}

fn read_jsonl(path: &Path) -> Result<Vec<(usize, Value)>> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v = serde_json::from_str(line).map_err(|source| DatasetError::Json {
            path: path.to_owned(),
            source,
        })?;
        out.push((i + 1, v));
    }
    Ok(out)
}

/// `*.parquet` files under `dir`, recursively, sorted by path (LeRobot's file order).
pub fn parquet_files_under(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_owned()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).map_err(io_err(&d))? {
            let p = e.map_err(io_err(&d))?.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "parquet") {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}
