//! The vocabulary is defined once: no crate of the workspace declares its own image, box,
//! variant enum, model observation or action reply again (the server, the dataset, the
//! embodiments and the model each had one). Reads every `.rs` under `crates/*/src`.

use std::path::{Path, PathBuf};

struct Item {
    file: PathBuf,
    kind: &'static str,
    name: String,
    /// Field names of a struct, variant names of an enum.
    members: Vec<String>,
    /// `name: type` of a struct's fields (whitespace removed).
    fields: Vec<(String, String)>,
}

fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            sources(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// Braced `struct` / `enum` items and their members, by a scan that is enough for rustfmt'd code.
fn items(file: &Path) -> Vec<Item> {
    let text = std::fs::read_to_string(file).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        let t = line.trim_start();
        let t = t
            .strip_prefix("pub(crate) ")
            .or_else(|| t.strip_prefix("pub "))
            .unwrap_or(t);
        let (kind, rest) = if let Some(r) = t.strip_prefix("struct ") {
            ("struct", r)
        } else if let Some(r) = t.strip_prefix("enum ") {
            ("enum", r)
        } else {
            continue;
        };
        if !rest.trim_end().ends_with('{') {
            continue;
        }
        let name: String = rest
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect();
        let indent = line.len() - line.trim_start().len();
        let (mut members, mut fields) = (Vec::new(), Vec::new());
        for body in &lines[i + 1..] {
            let b = body.trim();
            if b.starts_with('}') && body.len() - body.trim_start().len() == indent {
                break;
            }
            if body.len() - body.trim_start().len() != indent + 4
                || b.starts_with("//")
                || b.starts_with('#')
            {
                continue;
            }
            let b = b.strip_prefix("pub ").unwrap_or(b);
            let m: String = b
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            if m.is_empty() {
                continue;
            }
            if let Some((_, ty)) = b.split_once(':') {
                let ty: String = ty.chars().filter(|c| !c.is_whitespace()).collect();
                fields.push((m.clone(), ty.trim_end_matches(',').to_string()));
            }
            members.push(m);
        }
        out.push(Item {
            file: file.to_owned(),
            kind,
            name,
            members,
            fields,
        });
    }
    out
}

fn workspace_items() -> Vec<Item> {
    let crates = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut files = Vec::new();
    for c in std::fs::read_dir(&crates).unwrap().flatten() {
        sources(&c.path().join("src"), &mut files);
    }
    assert!(files.len() > 50, "found only {} source files", files.len());
    files.iter().flat_map(|f| items(f)).collect()
}

fn has(it: &Item, names: &[&str]) -> bool {
    names.iter().all(|n| it.members.iter().any(|m| m == n))
}

fn field_type<'a>(it: &'a Item, name: &str) -> Option<&'a str> {
    it.fields
        .iter()
        .find(|(n, _)| n == name)
        .map(|(_, t)| t.as_str())
}

/// What a second definition of each vocabulary type would look like.
fn duplicate_of(it: &Item) -> Option<&'static str> {
    let bytes = field_type(it, "data") == Some("Vec<u8>");
    match it.kind {
        "struct" if bytes && (has(it, &["height", "width"]) || has(it, &["h", "w"])) => {
            Some("RgbImage")
        }
        "struct" if has(it, &["x1", "y1", "x2", "y2"]) || has(it, &["x0", "y0", "x1", "y1"]) => {
            Some("PixelBox")
        }
        "struct"
            if has(it, &["images", "state", "prompt"])
                && field_type(it, "state") == Some("Vec<f32>")
                && field_type(it, "images").is_some_and(|t| t.contains("Option<")) =>
        {
            Some("Observation")
        }
        "struct"
            if has(it, &["actions", "horizon", "action_dim"])
                && field_type(it, "actions") == Some("Vec<f32>") =>
        {
            Some("ActionReply")
        }
        "enum" if has(it, &["Pi0", "Atvla"]) => Some("Mode"),
        _ => None,
    }
}

#[test]
fn each_vocabulary_type_is_defined_once_in_atvla_types() {
    let home = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let home = home.canonicalize().unwrap();
    let mut found: Vec<(&'static str, String, PathBuf)> = Vec::new();
    let mut stray = Vec::new();
    for it in workspace_items() {
        let Some(what) = duplicate_of(&it) else {
            continue;
        };
        let file = it.file.canonicalize().unwrap();
        if file.starts_with(&home) && it.name == what {
            found.push((what, it.name.clone(), file));
        } else {
            stray.push(format!(
                "{} {} in {} looks like a second {what}",
                it.kind,
                it.name,
                it.file.display()
            ));
        }
    }
    assert!(stray.is_empty(), "{}", stray.join("\n"));
    let mut names: Vec<&str> = found.iter().map(|f| f.0).collect();
    names.sort();
    assert_eq!(
        names,
        ["ActionReply", "Mode", "Observation", "PixelBox", "RgbImage"],
        "each defined exactly once in atvla-types"
    );
}

#[test]
fn the_scan_recognises_a_second_definition() {
    let dir = tempfile_dir();
    let f = dir.join("stray.rs");
    std::fs::write(
        &f,
        "pub struct CameraFrame {\n    pub height: usize,\n    pub width: usize,\n    pub data: Vec<u8>,\n}\n\
         pub(crate) enum ServeMode {\n    Pi0,\n    Registers,\n    Atvla,\n}\n\
         pub struct ModelInput {\n    pub images: Vec<Option<CameraFrame>>,\n    pub state: Vec<f32>,\n    pub prompt: String,\n}\n\
         struct Reply<D> {\n    actions: Vec<f32>,\n    horizon: usize,\n    action_dim: usize,\n    diagnostics: D,\n}\n\
         mod m {\n    pub struct B {\n        pub x1: f32,\n        pub y1: f32,\n        pub x2: f32,\n        pub y2: f32,\n    }\n}\n",
    )
    .unwrap();
    let got: Vec<Option<&str>> = items(&f).iter().map(duplicate_of).collect();
    assert_eq!(
        got,
        [
            Some("RgbImage"),
            Some("Mode"),
            Some("Observation"),
            Some("ActionReply"),
            Some("PixelBox")
        ]
    );
    std::fs::remove_dir_all(dir).unwrap();
}

fn tempfile_dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("atvla-types-scan-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}
