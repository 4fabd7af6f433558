//! `meta/info.json`, parsed leniently: datasets in the wild carry float `fps`, `names` as a
//! list, a nested list or `{"motors": [...]}`, CHW or HWC image shapes, v2.0's `video_info`
//! in place of `info`, and extra top-level keys. File paths always come from the templates
//! (`data_path`, `video_path`), never from a hard-coded layout (LeRobot's `DatasetInfo`,
//! `src/lerobot/datasets/utils.py`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::error::{io_err, DatasetError, Result};

/// The dataset layout generation (`codebase_version`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Codebase {
    /// v2.0 / v2.1: one data parquet (and one mp4 per camera) per episode, jsonl metadata.
    V2,
    /// v3.0: episodes concatenated into shared files, parquet metadata.
    V3,
}

/// What a feature holds, from its `dtype`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FeatureKind {
    /// PNG (or JPEG) bytes in the data parquet (`dtype: "image"`).
    Image,
    /// Frames in MP4 files (`dtype: "video"`).
    Video,
    /// `string` / `language`: not a tensor.
    Text,
    /// A numeric column (`float32`, `int64`, `bool`, ...).
    Numeric(String),
}

#[derive(Debug, Clone)]
pub struct Feature {
    pub kind: FeatureKind,
    /// The shape exactly as written in info.json.
    pub shape: Vec<usize>,
    /// `names` in whatever shape the file had.
    pub names: Value,
    /// Video stream properties (`info`, or v2.0's `video_info`).
    pub video_info: Option<Value>,
}

/// Image size in pixels, whichever order (HWC or CHW) the file used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Hwc {
    pub height: usize,
    pub width: usize,
    pub channels: usize,
}

impl Feature {
    pub fn is_visual(&self) -> bool {
        matches!(self.kind, FeatureKind::Image | FeatureKind::Video)
    }

    /// Number of scalars per frame (1 for scalar columns).
    pub fn numel(&self) -> usize {
        self.shape.iter().product::<usize>().max(1)
    }

    /// H, W, C of an image feature. CHW is recognised by `names` (`["channels", "height",
    /// "width"]`) or, without names, by a leading channel count of 1, 3 or 4 where the last
    /// axis is not one.
    pub fn hwc(&self) -> Option<Hwc> {
        if !self.is_visual() || self.shape.len() != 3 {
            return None;
        }
        let s = &self.shape;
        let names: Vec<String> = match &self.names {
            Value::Array(a) => a
                .iter()
                .filter_map(|v| v.as_str().map(str::to_owned))
                .collect(),
            _ => Vec::new(),
        };
        let chw = if names.len() == 3 {
            names[0].starts_with("channel")
        } else {
            matches!(s[0], 1 | 3 | 4) && !matches!(s[2], 1 | 3 | 4)
        };
        Some(if chw {
            Hwc {
                channels: s[0],
                height: s[1],
                width: s[2],
            }
        } else {
            Hwc {
                height: s[0],
                width: s[1],
                channels: s[2],
            }
        })
    }
}

/// `meta/info.json`.
#[derive(Debug, Clone)]
pub struct DatasetInfo {
    pub path: PathBuf,
    pub codebase_version: String,
    pub codebase: Codebase,
    pub fps: f64,
    pub features: BTreeMap<String, Feature>,
    pub total_episodes: usize,
    pub total_frames: usize,
    pub total_tasks: usize,
    pub chunks_size: usize,
    pub data_path: String,
    pub video_path: Option<String>,
    pub robot_type: Option<String>,
    /// The whole file, for keys this struct does not model.
    pub raw: Value,
}

/// Columns every LeRobot dataset has (`DEFAULT_FEATURES`, `src/lerobot/utils/constants.py`).
pub const DEFAULT_FEATURES: [&str; 5] = [
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

impl DatasetInfo {
    pub fn read(root: &Path) -> Result<Self> {
        let path = root.join("meta").join("info.json");
        let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
        let raw: Value = serde_json::from_str(&text).map_err(|source| DatasetError::Json {
            path: path.clone(),
            source,
        })?;
        Self::from_value(raw, path)
    }

    pub fn from_value(raw: Value, path: PathBuf) -> Result<Self> {
        let bad = |msg: String| DatasetError::Info {
            path: path.clone(),
            msg,
        };
        let obj = raw
            .as_object()
            .ok_or_else(|| bad("info.json is not a JSON object".into()))?;
        let codebase_version = obj
            .get("codebase_version")
            .and_then(Value::as_str)
            .ok_or_else(|| bad("missing `codebase_version`".into()))?
            .to_owned();
        let codebase = match codebase_version.trim_start_matches('v').split('.').next() {
            Some("2") => Codebase::V2,
            Some("3") => Codebase::V3,
            _ => {
                return Err(bad(format!(
                "unsupported codebase_version `{codebase_version}` (v2.0, v2.1 and v3.0 are read)"
            )))
            }
        };
        let fps = obj
            .get("fps")
            .and_then(Value::as_f64)
            .ok_or_else(|| bad("missing or non-numeric `fps`".into()))?;
        if !(fps.is_finite() && fps > 0.0) {
            return Err(bad(format!("fps {fps} is not positive")));
        }
        let count = |k: &str| -> Result<usize> {
            match obj.get(k) {
                Some(v) => v
                    .as_u64()
                    .map(|n| n as usize)
                    .ok_or_else(|| bad(format!("`{k}` is not a count"))),
                None => Err(bad(format!("missing `{k}`"))),
            }
        };
        let feats = obj
            .get("features")
            .and_then(Value::as_object)
            .ok_or_else(|| bad("missing `features`".into()))?;
        let mut features = BTreeMap::new();
        for (key, f) in feats {
            features.insert(key.clone(), parse_feature(key, f).map_err(&bad)?);
        }
        for k in DEFAULT_FEATURES {
            if !features.contains_key(k) {
                return Err(bad(format!(
                    "feature `{k}` is missing (every LeRobot dataset has it)"
                )));
            }
        }
        let data_path = obj
            .get("data_path")
            .and_then(Value::as_str)
            .ok_or_else(|| bad("missing `data_path`".into()))?
            .to_owned();
        let video_path = obj
            .get("video_path")
            .and_then(Value::as_str)
            .map(str::to_owned);
        if video_path.is_none() && features.values().any(|f| f.kind == FeatureKind::Video) {
            return Err(bad("video features but no `video_path`".into()));
        }
        Ok(Self {
            codebase_version,
            codebase,
            fps,
            features,
            total_episodes: count("total_episodes")?,
            total_frames: count("total_frames")?,
            total_tasks: count("total_tasks")?,
            chunks_size: obj
                .get("chunks_size")
                .and_then(Value::as_u64)
                .unwrap_or(1000) as usize,
            data_path,
            video_path,
            robot_type: obj
                .get("robot_type")
                .and_then(Value::as_str)
                .map(str::to_owned),
            raw,
            path,
        })
    }

    pub fn feature(&self, key: &str) -> Result<&Feature> {
        self.features
            .get(key)
            .ok_or_else(|| DatasetError::UnknownFeature(key.to_owned()))
    }

    /// Camera keys stored in the data parquet, sorted.
    pub fn image_keys(&self) -> Vec<String> {
        self.keys_of(|k| *k == FeatureKind::Image)
    }

    /// Camera keys stored as video, sorted.
    pub fn video_keys(&self) -> Vec<String> {
        self.keys_of(|k| *k == FeatureKind::Video)
    }

    /// All camera keys (image and video), sorted.
    pub fn camera_keys(&self) -> Vec<String> {
        self.keys_of(|k| matches!(k, FeatureKind::Image | FeatureKind::Video))
    }

    fn keys_of(&self, f: impl Fn(&FeatureKind) -> bool) -> Vec<String> {
        self.features
            .iter()
            .filter(|(_, v)| f(&v.kind))
            .map(|(k, _)| k.clone())
            .collect()
    }
}

fn parse_feature(key: &str, f: &Value) -> std::result::Result<Feature, String> {
    let dtype = f
        .get("dtype")
        .and_then(Value::as_str)
        .ok_or_else(|| format!("feature `{key}` has no `dtype`"))?;
    let kind = match dtype {
        "image" => FeatureKind::Image,
        "video" => FeatureKind::Video,
        "string" | "language" => FeatureKind::Text,
        other => FeatureKind::Numeric(other.to_owned()),
    };
    let shape = match f.get("shape") {
        Some(Value::Array(a)) => a
            .iter()
            .map(|d| {
                d.as_u64()
                    .map(|d| d as usize)
                    .ok_or_else(|| format!("feature `{key}`: shape entry {d} is not a size"))
            })
            .collect::<std::result::Result<Vec<_>, _>>()?,
        None | Some(Value::Null) => Vec::new(),
        Some(other) => return Err(format!("feature `{key}`: shape {other} is not a list")),
    };
    let video_info = f
        .get("info")
        .or_else(|| f.get("video_info"))
        .filter(|v| !v.is_null())
        .cloned();
    Ok(Feature {
        kind,
        shape,
        names: f.get("names").cloned().unwrap_or(Value::Null),
        video_info,
    })
}

/// Expands a Python `str.format` template as LeRobot writes them: `{name}` and `{name:03d}`.
pub fn format_template(
    template: &str,
    vars: &[(&str, TemplateArg)],
) -> std::result::Result<String, String> {
    let mut out = String::with_capacity(template.len() + 16);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .ok_or_else(|| format!("unclosed `{{` in template `{template}`"))?
            + open;
        let field = &rest[open + 1..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let value = vars
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| v)
            .ok_or_else(|| {
                format!(
                    "template `{template}` uses `{{{name}}}`, which this layout does not define"
                )
            })?;
        match value {
            TemplateArg::Int(i) => {
                let width: usize = spec
                    .trim_end_matches('d')
                    .trim_start_matches('0')
                    .parse()
                    .unwrap_or(0);
                out.push_str(&format!("{i:0width$}"));
            }
            TemplateArg::Str(s) => out.push_str(s),
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

#[derive(Debug, Clone)]
pub enum TemplateArg {
    Int(i64),
    Str(String),
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn minimal(extra: Value) -> Value {
        let mut v = json!({
            "codebase_version": "v3.0", "fps": 10, "total_episodes": 1, "total_frames": 2, "total_tasks": 1,
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "video_path": null,
            "features": {
                "timestamp": {"dtype": "float32", "shape": [1], "names": null},
                "frame_index": {"dtype": "int64", "shape": [1], "names": null},
                "episode_index": {"dtype": "int64", "shape": [1], "names": null},
                "index": {"dtype": "int64", "shape": [1], "names": null},
                "task_index": {"dtype": "int64", "shape": [1], "names": null},
            }
        });
        for (k, x) in extra.as_object().into_iter().flatten() {
            if k == "features" {
                for (fk, fv) in x.as_object().into_iter().flatten() {
                    v["features"][fk] = fv.clone();
                }
            } else {
                v[k] = x.clone();
            }
        }
        v
    }

    #[test]
    fn lenient_fields_parse() {
        let v = minimal(json!({
            "fps": 10.0, "split_unit": "episodes", "source_suites": ["x"],
            "features": {
                "chw": {"dtype": "image", "shape": [3, 20, 28], "names": ["channels", "height", "width"]},
                "hwc": {"dtype": "video", "shape": [20, 28, 3], "names": null, "video_info": {"video.fps": 10.0}},
                "state": {"dtype": "float32", "shape": [8], "names": {"motors": ["a", "b"]}},
            },
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        }));
        let info = DatasetInfo::from_value(v, "info.json".into()).unwrap();
        assert_eq!(info.fps, 10.0);
        let want = Hwc {
            height: 20,
            width: 28,
            channels: 3,
        };
        assert_eq!(info.features["chw"].hwc(), Some(want));
        assert_eq!(info.features["hwc"].hwc(), Some(want));
        assert!(info.features["hwc"].video_info.is_some());
        assert_eq!(
            info.camera_keys(),
            vec!["chw".to_string(), "hwc".to_string()]
        );
    }

    #[test]
    fn missing_default_feature_is_named() {
        let mut v = minimal(json!({}));
        v["features"].as_object_mut().unwrap().remove("task_index");
        let e = DatasetInfo::from_value(v, "x/info.json".into())
            .unwrap_err()
            .to_string();
        assert!(e.contains("task_index") && e.contains("x/info.json"), "{e}");
    }

    #[test]
    fn templates_expand_like_python_format() {
        let s = format_template(
            "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            &[
                ("video_key", TemplateArg::Str("cam".into())),
                ("chunk_index", TemplateArg::Int(2)),
                ("file_index", TemplateArg::Int(17)),
            ],
        )
        .unwrap();
        assert_eq!(s, "videos/cam/chunk-002/file-017.mp4");
        assert!(format_template("{nope}", &[]).unwrap_err().contains("nope"));
    }
}
