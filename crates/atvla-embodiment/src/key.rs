//! Request keys: one literal top-level key, or a path into nested maps.

use std::fmt;

use serde::{Deserialize, Serialize};

/// A request key. In JSON a string is one top-level key taken literally (`"observation/image"` is a
/// single key, as openpi's LIBERO client sends it); an array of strings is a path into nested maps
/// (`["images", "cam_high"]`, as ALOHA sends it).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(from = "KeyRepr", into = "KeyRepr")]
pub struct KeyPath(pub Vec<String>);

#[derive(Serialize, Deserialize)]
#[serde(untagged)]
enum KeyRepr {
    One(String),
    Path(Vec<String>),
}

impl From<KeyRepr> for KeyPath {
    fn from(r: KeyRepr) -> Self {
        match r {
            KeyRepr::One(s) => KeyPath(vec![s]),
            KeyRepr::Path(p) => KeyPath(p),
        }
    }
}

impl From<KeyPath> for KeyRepr {
    fn from(k: KeyPath) -> Self {
        match <[String; 1]>::try_from(k.0) {
            Ok([one]) => KeyRepr::One(one),
            Err(path) => KeyRepr::Path(path),
        }
    }
}

impl KeyPath {
    /// A single top-level key.
    pub fn key(s: &str) -> Self {
        KeyPath(vec![s.to_string()])
    }

    /// A nested path.
    pub fn path(parts: &[&str]) -> Self {
        KeyPath(parts.iter().map(|s| s.to_string()).collect())
    }

    /// The first `n` parts (for errors about an intermediate map).
    pub fn prefix(&self, n: usize) -> KeyPath {
        KeyPath(self.0[..n.min(self.0.len())].to_vec())
    }
}

/// Python-like: `'observation/image'`, `'images']['cam_high']`.
impl fmt::Display for KeyPath {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut parts = self.0.iter();
        if let Some(first) = parts.next() {
            write!(f, "'{first}'")?;
        }
        for p in parts {
            write!(f, "['{p}']")?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn string_is_one_key_array_is_a_path() {
        let one: KeyPath = serde_json::from_str(r#""observation/image""#).unwrap();
        assert_eq!(one, KeyPath::key("observation/image"));
        let path: KeyPath = serde_json::from_str(r#"["images", "cam_high"]"#).unwrap();
        assert_eq!(path.to_string(), "'images'['cam_high']");
        assert_eq!(
            serde_json::to_string(&one).unwrap(),
            r#""observation/image""#
        );
        assert_eq!(
            serde_json::to_string(&path).unwrap(),
            r#"["images","cam_high"]"#
        );
    }
}
