//! Encoding: replies in openpi's key order.

use rmpv::Value;

use super::NdArray;

/// The msgpack value of an array, keys as bin in openpi's order. A 0-d array is still written as an
/// ndarray map (numpy would do the same for a 0-d `np.ndarray`).
pub fn ndarray_value(arr: &NdArray) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (
            Value::Binary(b"data".to_vec()),
            Value::Binary(arr.data.to_le_bytes()),
        ),
        (
            Value::Binary(b"dtype".to_vec()),
            Value::from(arr.dtype().numpy_str()),
        ),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(arr.shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// Converts JSON to msgpack the way Python's `msgpack.packb(json.loads(...))` would: integers stay
/// integers, other numbers become f64, objects become str-keyed maps.
pub fn json_to_value(j: &serde_json::Value) -> Value {
    match j {
        serde_json::Value::Null => Value::Nil,
        serde_json::Value::Bool(b) => Value::Boolean(*b),
        serde_json::Value::Number(n) => {
            if let Some(i) = n.as_i64() {
                Value::from(i)
            } else if let Some(u) = n.as_u64() {
                Value::from(u)
            } else {
                Value::F64(n.as_f64().unwrap_or(f64::NAN))
            }
        }
        serde_json::Value::String(s) => Value::from(s.as_str()),
        serde_json::Value::Array(a) => Value::Array(a.iter().map(json_to_value).collect()),
        serde_json::Value::Object(o) => Value::Map(
            o.iter()
                .map(|(k, v)| (Value::from(k.as_str()), json_to_value(v)))
                .collect(),
        ),
    }
}

/// Serialises a msgpack value.
pub fn pack(value: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    rmpv::encode::write_value(&mut out, value).expect("msgpack encoding into a Vec cannot fail");
    out
}
