//! The msgpack-numpy wire codec used by openpi (`openpi_client/msgpack_numpy.py`).
//!
//! openpi does not use a msgpack ext type for arrays. A numpy array travels as a plain 4-entry map whose
//! keys are msgpack **bin** (bytes), not str:
//!
//! ```text
//! {b"__ndarray__": true, b"data": bin(C-order bytes), b"dtype": str("<f4"), b"shape": [d0, d1, …]}
//! ```
//!
//! and a numpy scalar (`np.bool_`, `np.int64`, …) as `{b"__npgeneric__": true, b"data": item, b"dtype": str}`.
//! The Python decoder rebuilds every map that holds the bin key `__ndarray__` (or `__npgeneric__`) and
//! leaves all other maps alone; [`decode`] does the same, bottom-up, into [`Item`]s. Numpy scalars are
//! returned as 0-d arrays (shape `[]`), which is what they are to numpy.
//!
//! Decoding is strict where the Python side is lenient, because a silently misread observation is worse
//! than an error: the data length must equal `product(shape) × itemsize` exactly (numpy accepts a longer
//! buffer), big-endian dtypes are rejected (numpy would byte-swap), and trailing bytes after the top-level
//! value are an error (msgpack-python raises `ExtraData` too).
//!
//! Encoding writes keys in the order openpi's `pack_array` does (`__ndarray__`, `data`, `dtype`, `shape`),
//! so a reply is byte-identical to what openpi's Packer would produce for the same arrays.

use std::fmt;

use rmpv::{Value, ValueRef};

/// Nesting depth accepted by the decoder. Observations are at most 3 levels deep (top-level map →
/// `images` map → ndarray map); 64 leaves room for odd clients while keeping recursion shallow.
pub const MAX_DEPTH: usize = 64;

/// Errors from decoding or validating msgpack-numpy bytes.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum CodecError {
    /// The bytes are not a complete msgpack value.
    #[error("malformed msgpack: {0}")]
    Malformed(String),
    /// Bytes remain after the top-level value.
    #[error("malformed msgpack: {0} trailing bytes after the top-level value")]
    TrailingBytes(usize),
    /// The top-level value is not a map.
    #[error("expected a msgpack map at the top level, got {0}")]
    NotAMap(&'static str),
    /// A numpy dtype string this codec does not handle.
    #[error("unsupported numpy dtype {0:?} (supported: |b1, |u1, <i4, <i8, <f4, <f8)")]
    UnsupportedDtype(String),
    /// A big-endian dtype such as `>f4`.
    #[error("big-endian numpy dtype {0:?} is not supported; send little-endian data (e.g. '<f4')")]
    BigEndian(String),
    /// An ndarray/npgeneric map that lacks a field or has one of the wrong msgpack type.
    #[error("invalid ndarray map: {0}")]
    InvalidArrayMap(String),
    /// `data` does not hold exactly `product(shape) × itemsize` bytes.
    #[error(
        "ndarray data has {got} bytes but shape {shape:?} with dtype {dtype} needs {expected}"
    )]
    DataLength {
        /// The array shape.
        shape: Vec<usize>,
        /// The dtype string.
        dtype: &'static str,
        /// Required byte count.
        expected: usize,
        /// Actual byte count.
        got: usize,
    },
    /// A boolean array holds a byte other than 0 or 1.
    #[error("bool ndarray holds byte {0:#04x}; only 0 and 1 are valid")]
    InvalidBool(u8),
    /// The shape's element count overflows.
    #[error("ndarray shape {0:?} is too large")]
    ShapeOverflow(Vec<u64>),
    /// A map key or string is not valid UTF-8.
    #[error("invalid UTF-8 in a msgpack string")]
    InvalidUtf8,
    /// msgpack ext types are never produced by openpi clients.
    #[error("msgpack ext type {0} is not supported")]
    ExtType(i8),
}

/// Element type of an [`NdArray`], named after numpy's `dtype.str`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum DType {
    /// `|b1`
    Bool,
    /// `|u1`
    U8,
    /// `<i4`
    I32,
    /// `<i8`
    I64,
    /// `<f4`
    F32,
    /// `<f8`
    F64,
}

impl DType {
    /// Parses a numpy `dtype.str`. Byte-order prefixes: `<` (little), `|` (not applicable), `=` or none
    /// (native, i.e. little on every platform we serve from). `>` is rejected for multi-byte types.
    pub fn parse(s: &str) -> Result<Self, CodecError> {
        let (order, code) = match s.as_bytes().first() {
            Some(b'<' | b'>' | b'|' | b'=') => (s.as_bytes()[0], &s[1..]),
            _ => (b'=', s),
        };
        let dtype = match code {
            "b1" | "?" => DType::Bool,
            "u1" | "B" => DType::U8,
            "i4" => DType::I32,
            "i8" => DType::I64,
            "f4" => DType::F32,
            "f8" => DType::F64,
            _ => return Err(CodecError::UnsupportedDtype(s.to_string())),
        };
        if order == b'>' && dtype.itemsize() > 1 {
            return Err(CodecError::BigEndian(s.to_string()));
        }
        if cfg!(target_endian = "big") && order == b'=' && dtype.itemsize() > 1 {
            // Native order would be big-endian here; we only decode little-endian bytes.
            return Err(CodecError::BigEndian(s.to_string()));
        }
        Ok(dtype)
    }

    /// The canonical numpy `dtype.str` (what numpy itself writes).
    pub fn numpy_str(self) -> &'static str {
        match self {
            DType::Bool => "|b1",
            DType::U8 => "|u1",
            DType::I32 => "<i4",
            DType::I64 => "<i8",
            DType::F32 => "<f4",
            DType::F64 => "<f8",
        }
    }

    /// Bytes per element.
    pub fn itemsize(self) -> usize {
        match self {
            DType::Bool | DType::U8 => 1,
            DType::I32 | DType::F32 => 4,
            DType::I64 | DType::F64 => 8,
        }
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.numpy_str())
    }
}

/// Typed, owned element storage of an [`NdArray`] (C order).
#[derive(Debug, Clone, PartialEq)]
pub enum ArrayData {
    /// `|b1`
    Bool(Vec<bool>),
    /// `|u1`
    U8(Vec<u8>),
    /// `<i4`
    I32(Vec<i32>),
    /// `<i8`
    I64(Vec<i64>),
    /// `<f4`
    F32(Vec<f32>),
    /// `<f8`
    F64(Vec<f64>),
}

impl ArrayData {
    /// Number of elements.
    pub fn len(&self) -> usize {
        match self {
            ArrayData::Bool(v) => v.len(),
            ArrayData::U8(v) => v.len(),
            ArrayData::I32(v) => v.len(),
            ArrayData::I64(v) => v.len(),
            ArrayData::F32(v) => v.len(),
            ArrayData::F64(v) => v.len(),
        }
    }

    /// True when there are no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The dtype of this storage.
    pub fn dtype(&self) -> DType {
        match self {
            ArrayData::Bool(_) => DType::Bool,
            ArrayData::U8(_) => DType::U8,
            ArrayData::I32(_) => DType::I32,
            ArrayData::I64(_) => DType::I64,
            ArrayData::F32(_) => DType::F32,
            ArrayData::F64(_) => DType::F64,
        }
    }

    fn from_le_bytes(dtype: DType, bytes: &[u8]) -> Result<Self, CodecError> {
        Ok(match dtype {
            DType::Bool => ArrayData::Bool(
                bytes
                    .iter()
                    .map(|&b| match b {
                        0 => Ok(false),
                        1 => Ok(true),
                        other => Err(CodecError::InvalidBool(other)),
                    })
                    .collect::<Result<_, _>>()?,
            ),
            DType::U8 => ArrayData::U8(bytes.to_vec()),
            DType::I32 => ArrayData::I32(
                bytes
                    .chunks_exact(4)
                    .map(|c| i32::from_le_bytes(c.try_into().unwrap()))
                    .collect(),
            ),
            DType::I64 => ArrayData::I64(
                bytes
                    .chunks_exact(8)
                    .map(|c| i64::from_le_bytes(c.try_into().unwrap()))
                    .collect(),
            ),
            DType::F32 => ArrayData::F32(
                bytes
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                    .collect(),
            ),
            DType::F64 => ArrayData::F64(
                bytes
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
                    .collect(),
            ),
        })
    }

    fn to_le_bytes(&self) -> Vec<u8> {
        match self {
            ArrayData::Bool(v) => v.iter().map(|&b| b as u8).collect(),
            ArrayData::U8(v) => v.clone(),
            ArrayData::I32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ArrayData::I64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ArrayData::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ArrayData::F64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }
}

/// An n-dimensional array: a shape and C-order element storage whose length is the shape product.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    shape: Vec<usize>,
    data: ArrayData,
}

impl NdArray {
    /// Builds an array, checking that the element count matches the shape (`[]` holds one element).
    pub fn new(shape: Vec<usize>, data: ArrayData) -> Result<Self, CodecError> {
        let expected = shape
            .iter()
            .try_fold(1usize, |acc, &d| acc.checked_mul(d))
            .ok_or_else(|| CodecError::ShapeOverflow(shape.iter().map(|&d| d as u64).collect()))?;
        if expected != data.len() {
            return Err(CodecError::DataLength {
                dtype: data.dtype().numpy_str(),
                expected: expected * data.dtype().itemsize(),
                got: data.len() * data.dtype().itemsize(),
                shape,
            });
        }
        Ok(NdArray { shape, data })
    }

    /// A float32 array (what replies carry).
    pub fn from_f32(shape: Vec<usize>, data: Vec<f32>) -> Result<Self, CodecError> {
        Self::new(shape, ArrayData::F32(data))
    }

    /// A float64 array.
    pub fn from_f64(shape: Vec<usize>, data: Vec<f64>) -> Result<Self, CodecError> {
        Self::new(shape, ArrayData::F64(data))
    }

    /// The shape (`[]` for a numpy scalar).
    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    /// Number of dimensions.
    pub fn ndim(&self) -> usize {
        self.shape.len()
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// True when the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The element type.
    pub fn dtype(&self) -> DType {
        self.data.dtype()
    }

    /// The typed elements.
    pub fn data(&self) -> &ArrayData {
        &self.data
    }

    /// Consumes the array, returning its elements.
    pub fn into_data(self) -> ArrayData {
        self.data
    }

    /// Elements converted to f64 (bools as 0/1).
    pub fn to_f64_vec(&self) -> Vec<f64> {
        match &self.data {
            ArrayData::Bool(v) => v.iter().map(|&b| b as u8 as f64).collect(),
            ArrayData::U8(v) => v.iter().map(|&x| x as f64).collect(),
            ArrayData::I32(v) => v.iter().map(|&x| x as f64).collect(),
            ArrayData::I64(v) => v.iter().map(|&x| x as f64).collect(),
            ArrayData::F32(v) => v.iter().map(|&x| x as f64).collect(),
            ArrayData::F64(v) => v.clone(),
        }
    }
}

/// A decoded msgpack value with numpy arrays recognised (the result of openpi's `unpackb`).
#[derive(Debug, Clone, PartialEq)]
pub enum Item {
    /// `None`
    Nil,
    /// `bool`
    Bool(bool),
    /// `int` (msgpack integers span i64 and u64, so i128 holds both).
    Int(i128),
    /// `float` (msgpack f32 values are widened).
    Float(f64),
    /// `str`
    Str(String),
    /// `bytes`
    Bin(Vec<u8>),
    /// `list`
    List(Vec<Item>),
    /// A map that is not an ndarray; keys in wire order.
    Map(Dict),
    /// An ndarray or numpy scalar (0-d).
    Array(NdArray),
}

impl Item {
    /// A short type name for error messages.
    pub fn type_name(&self) -> &'static str {
        match self {
            Item::Nil => "nil",
            Item::Bool(_) => "bool",
            Item::Int(_) => "int",
            Item::Float(_) => "float",
            Item::Str(_) => "str",
            Item::Bin(_) => "bin",
            Item::List(_) => "list",
            Item::Map(_) => "map",
            Item::Array(_) => "ndarray",
        }
    }
}

/// A msgpack map as an ordered list of pairs (keys need not be strings).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Dict(pub Vec<(Item, Item)>);

impl Dict {
    /// The value under a string key. Bin keys with the same bytes also match: Python clients send str
    /// keys, but a client packing with `use_bin_type=False` habits should not be refused for it.
    pub fn get(&self, key: &str) -> Option<&Item> {
        self.0.iter().find_map(|(k, v)| match k {
            Item::Str(s) if s == key => Some(v),
            Item::Bin(b) if b.as_slice() == key.as_bytes() => Some(v),
            _ => None,
        })
    }

    /// The string keys, for error messages.
    pub fn str_keys(&self) -> Vec<String> {
        self.0
            .iter()
            .filter_map(|(k, _)| match k {
                Item::Str(s) => Some(s.clone()),
                Item::Bin(b) => Some(format!("b{:?}", String::from_utf8_lossy(b))),
                _ => None,
            })
            .collect()
    }

    /// True if the map has a *str* key `__ndarray__`: an array packed with the wrong key type, which
    /// openpi's decoder (and ours) leaves as a plain map. Used to give a precise error.
    pub fn looks_like_str_keyed_ndarray(&self) -> bool {
        self.0
            .iter()
            .any(|(k, _)| matches!(k, Item::Str(s) if s == "__ndarray__"))
    }
}

/// Decodes one msgpack value with numpy arrays recognised.
pub fn decode(bytes: &[u8]) -> Result<Item, CodecError> {
    let mut rd = bytes;
    let value = rmpv::decode::read_value_ref_with_max_depth(&mut rd, MAX_DEPTH)
        .map_err(|e| CodecError::Malformed(e.to_string()))?;
    if !rd.is_empty() {
        return Err(CodecError::TrailingBytes(rd.len()));
    }
    convert(&value)
}

/// Decodes a msgpack value that must be a map (an observation).
pub fn decode_map(bytes: &[u8]) -> Result<Dict, CodecError> {
    match decode(bytes)? {
        Item::Map(d) => Ok(d),
        other => Err(CodecError::NotAMap(other.type_name())),
    }
}

fn convert(v: &ValueRef<'_>) -> Result<Item, CodecError> {
    Ok(match v {
        ValueRef::Nil => Item::Nil,
        ValueRef::Boolean(b) => Item::Bool(*b),
        ValueRef::Integer(i) => Item::Int(integer(i)),
        ValueRef::F32(x) => Item::Float(*x as f64),
        ValueRef::F64(x) => Item::Float(*x),
        ValueRef::String(s) => Item::Str(s.as_str().ok_or(CodecError::InvalidUtf8)?.to_string()),
        ValueRef::Binary(b) => Item::Bin(b.to_vec()),
        ValueRef::Array(items) => Item::List(items.iter().map(convert).collect::<Result<_, _>>()?),
        ValueRef::Map(pairs) => {
            if has_bin_key(pairs, b"__ndarray__") {
                Item::Array(ndarray_from_map(pairs)?)
            } else if has_bin_key(pairs, b"__npgeneric__") {
                Item::Array(npgeneric_from_map(pairs)?)
            } else {
                Item::Map(Dict(
                    pairs
                        .iter()
                        .map(|(k, v)| Ok((convert(k)?, convert(v)?)))
                        .collect::<Result<_, CodecError>>()?,
                ))
            }
        }
        ValueRef::Ext(ty, _) => return Err(CodecError::ExtType(*ty)),
    })
}

fn integer(i: &rmpv::Integer) -> i128 {
    i.as_i64()
        .map(i128::from)
        .or_else(|| i.as_u64().map(i128::from))
        .unwrap_or_default()
}

fn has_bin_key(pairs: &[(ValueRef<'_>, ValueRef<'_>)], key: &[u8]) -> bool {
    pairs
        .iter()
        .any(|(k, _)| matches!(k, ValueRef::Binary(b) if *b == key))
}

fn bin_field<'a, 'b>(
    pairs: &'b [(ValueRef<'a>, ValueRef<'a>)],
    key: &str,
) -> Option<&'b ValueRef<'a>> {
    pairs.iter().find_map(|(k, v)| match k {
        ValueRef::Binary(b) if *b == key.as_bytes() => Some(v),
        _ => None,
    })
}

fn dtype_field(pairs: &[(ValueRef<'_>, ValueRef<'_>)]) -> Result<DType, CodecError> {
    // openpi writes dtype as str; numpy also accepts bytes, so we do too.
    let s = match bin_field(pairs, "dtype") {
        Some(ValueRef::String(s)) => s.as_str().ok_or(CodecError::InvalidUtf8)?.to_string(),
        Some(ValueRef::Binary(b)) => std::str::from_utf8(b)
            .map_err(|_| CodecError::InvalidUtf8)?
            .to_string(),
        Some(_) => return Err(CodecError::InvalidArrayMap("'dtype' must be a str".into())),
        None => return Err(CodecError::InvalidArrayMap("missing b'dtype'".into())),
    };
    DType::parse(&s)
}

fn ndarray_from_map(pairs: &[(ValueRef<'_>, ValueRef<'_>)]) -> Result<NdArray, CodecError> {
    let dtype = dtype_field(pairs)?;
    let data = match bin_field(pairs, "data") {
        Some(ValueRef::Binary(b)) => *b,
        Some(other) => {
            return Err(CodecError::InvalidArrayMap(format!(
                "'data' must be bin, got {}",
                value_ref_type(other)
            )))
        }
        None => return Err(CodecError::InvalidArrayMap("missing b'data'".into())),
    };
    let shape_items = match bin_field(pairs, "shape") {
        Some(ValueRef::Array(items)) => items,
        Some(_) => {
            return Err(CodecError::InvalidArrayMap(
                "'shape' must be an array of ints".into(),
            ))
        }
        None => return Err(CodecError::InvalidArrayMap("missing b'shape'".into())),
    };
    let mut shape = Vec::with_capacity(shape_items.len().min(32));
    for d in shape_items {
        match d {
            ValueRef::Integer(i) => match i.as_u64() {
                Some(d) => shape.push(d),
                None => {
                    return Err(CodecError::InvalidArrayMap(
                        "negative dimension in 'shape'".into(),
                    ))
                }
            },
            _ => {
                return Err(CodecError::InvalidArrayMap(
                    "'shape' must be an array of ints".into(),
                ))
            }
        }
    }
    let count = shape
        .iter()
        .try_fold(1u64, |acc, &d| acc.checked_mul(d))
        .and_then(|n| n.checked_mul(dtype.itemsize() as u64))
        .ok_or_else(|| CodecError::ShapeOverflow(shape.clone()))?;
    let shape: Vec<usize> = shape.iter().map(|&d| d as usize).collect();
    if count != data.len() as u64 {
        return Err(CodecError::DataLength {
            shape,
            dtype: dtype.numpy_str(),
            expected: usize::try_from(count).unwrap_or(usize::MAX),
            got: data.len(),
        });
    }
    NdArray::new(shape, ArrayData::from_le_bytes(dtype, data)?)
}

fn npgeneric_from_map(pairs: &[(ValueRef<'_>, ValueRef<'_>)]) -> Result<NdArray, CodecError> {
    let dtype = dtype_field(pairs)?;
    let item = bin_field(pairs, "data")
        .ok_or_else(|| CodecError::InvalidArrayMap("missing b'data'".into()))?;
    let bad = || {
        CodecError::InvalidArrayMap(format!(
            "numpy scalar of dtype {dtype} cannot hold a {}",
            value_ref_type(item)
        ))
    };
    let data = match (dtype, item) {
        (DType::Bool, ValueRef::Boolean(b)) => ArrayData::Bool(vec![*b]),
        (DType::U8, ValueRef::Integer(i)) => ArrayData::U8(vec![i
            .as_u64()
            .and_then(|x| u8::try_from(x).ok())
            .ok_or_else(bad)?]),
        (DType::I32, ValueRef::Integer(i)) => ArrayData::I32(vec![i
            .as_i64()
            .and_then(|x| i32::try_from(x).ok())
            .ok_or_else(bad)?]),
        (DType::I64, ValueRef::Integer(i)) => ArrayData::I64(vec![i.as_i64().ok_or_else(bad)?]),
        (DType::F32, ValueRef::F32(x)) => ArrayData::F32(vec![*x]),
        (DType::F32, ValueRef::F64(x)) => ArrayData::F32(vec![*x as f32]),
        (DType::F64, ValueRef::F64(x)) => ArrayData::F64(vec![*x]),
        (DType::F64, ValueRef::F32(x)) => ArrayData::F64(vec![*x as f64]),
        _ => return Err(bad()),
    };
    NdArray::new(vec![], data)
}

fn value_ref_type(v: &ValueRef<'_>) -> &'static str {
    match v {
        ValueRef::Nil => "nil",
        ValueRef::Boolean(_) => "bool",
        ValueRef::Integer(_) => "int",
        ValueRef::F32(_) | ValueRef::F64(_) => "float",
        ValueRef::String(_) => "str",
        ValueRef::Binary(_) => "bin",
        ValueRef::Array(_) => "array",
        ValueRef::Map(_) => "map",
        ValueRef::Ext(..) => "ext",
    }
}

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

#[cfg(test)]
mod tests {
    use super::*;

    /// Packs an ndarray map the way openpi-client 0.1.2 does (`pack_array`), by hand, so the decoder is
    /// tested against the wire format and not against our own encoder.
    fn py_ndarray(dtype: &str, shape: &[u64], data: &[u8]) -> Vec<u8> {
        let mut out = vec![0x84];
        out.extend([0xc4, 11]);
        out.extend(b"__ndarray__");
        out.push(0xc3);
        out.extend([0xc4, 4]);
        out.extend(b"data");
        if data.len() < 256 {
            out.extend([0xc4, data.len() as u8]);
        } else if data.len() < 65536 {
            out.push(0xc5);
            out.extend((data.len() as u16).to_be_bytes());
        } else {
            out.push(0xc6);
            out.extend((data.len() as u32).to_be_bytes());
        }
        out.extend(data);
        out.extend([0xc4, 5]);
        out.extend(b"dtype");
        out.push(0xa0 | dtype.len() as u8);
        out.extend(dtype.as_bytes());
        out.extend([0xc4, 5]);
        out.extend(b"shape");
        out.push(0x90 | shape.len() as u8);
        for &d in shape {
            if d < 128 {
                out.push(d as u8);
            } else {
                out.push(0xcd);
                out.extend((d as u16).to_be_bytes());
            }
        }
        out
    }

    fn fixstr(s: &str) -> Vec<u8> {
        let mut out = vec![0xa0 | s.len() as u8];
        out.extend(s.as_bytes());
        out
    }

    #[test]
    fn reply_bytes_match_protocol_reference() {
        // serving-protocol.md §4: `82 a7 "actions" 84 c4 0b "__ndarray__" c3 c4 04 "data" c5 01 18 <280 bytes>
        // c4 05 "dtype" a3 "<f4" c4 05 "shape" 92 0a 07 …` for 10×7 f32 actions.
        let actions: Vec<f32> = (0..70).map(|i| i as f32 * 0.5).collect();
        let arr = NdArray::from_f32(vec![10, 7], actions.clone()).unwrap();
        let reply = Value::Map(vec![
            (Value::from("actions"), ndarray_value(&arr)),
            (
                Value::from("server_timing"),
                Value::Map(vec![(Value::from("infer_ms"), Value::F64(1.5))]),
            ),
        ]);
        let bytes = pack(&reply);
        let mut expected = vec![0x82];
        expected.extend(fixstr("actions"));
        expected.extend([0x84, 0xc4, 0x0b]);
        expected.extend(b"__ndarray__");
        expected.extend([0xc3, 0xc4, 0x04]);
        expected.extend(b"data");
        expected.extend([0xc5, 0x01, 0x18]);
        expected.extend(actions.iter().flat_map(|x| x.to_le_bytes()));
        expected.extend([0xc4, 0x05]);
        expected.extend(b"dtype");
        expected.extend([0xa3]);
        expected.extend(b"<f4");
        expected.extend([0xc4, 0x05]);
        expected.extend(b"shape");
        expected.extend([0x92, 0x0a, 0x07]);
        assert_eq!(&bytes[..expected.len()], &expected[..]);
        // The rest: "server_timing" → {"infer_ms": f64 1.5}, as msgpack-python writes floats (0xcb).
        let mut tail = fixstr("server_timing");
        tail.push(0x81);
        tail.extend(fixstr("infer_ms"));
        tail.push(0xcb);
        tail.extend(1.5f64.to_be_bytes());
        assert_eq!(&bytes[expected.len()..], &tail[..]);
        // And it round-trips.
        let back = decode_map(&bytes).unwrap();
        assert_eq!(back.get("actions"), Some(&Item::Array(arr)));
    }

    #[test]
    fn decodes_a_libero_observation() {
        let img: Vec<u8> = (0..224 * 224 * 3).map(|i| (i % 251) as u8).collect();
        let state = [0.1f64, -0.2, 0.3, 1.0, 2.0, 3.0, 0.04, -0.04];
        let state_bytes: Vec<u8> = state.iter().flat_map(|x| x.to_le_bytes()).collect();
        let mut req = vec![0x84];
        req.extend([0xb1]); // fixstr 17
        req.extend(b"observation/image");
        req.extend(py_ndarray("|u1", &[224, 224, 3], &img));
        req.extend([0xb7]); // fixstr 23
        req.extend(b"observation/wrist_image");
        req.extend(py_ndarray("|u1", &[224, 224, 3], &img));
        req.extend([0xb1]);
        req.extend(b"observation/state");
        req.extend(py_ndarray("<f8", &[8], &state_bytes));
        req.extend(fixstr("prompt"));
        req.extend(fixstr("pick up the bowl"));
        let d = decode_map(&req).unwrap();
        let Some(Item::Array(a)) = d.get("observation/image") else {
            panic!()
        };
        assert_eq!(a.shape(), &[224, 224, 3]);
        assert_eq!(a.data(), &ArrayData::U8(img));
        let Some(Item::Array(s)) = d.get("observation/state") else {
            panic!()
        };
        assert_eq!(s.data(), &ArrayData::F64(state.to_vec()));
        assert_eq!(d.get("prompt"), Some(&Item::Str("pick up the bowl".into())));
    }

    #[test]
    fn decodes_all_supported_dtypes() {
        let cases: Vec<(&str, Vec<u8>, ArrayData)> = vec![
            ("|u1", vec![1, 2], ArrayData::U8(vec![1, 2])),
            ("|b1", vec![0, 1], ArrayData::Bool(vec![false, true])),
            (
                "<i4",
                [-1i32, 7].iter().flat_map(|x| x.to_le_bytes()).collect(),
                ArrayData::I32(vec![-1, 7]),
            ),
            (
                "<i8",
                [-1i64, 7].iter().flat_map(|x| x.to_le_bytes()).collect(),
                ArrayData::I64(vec![-1, 7]),
            ),
            (
                "<f4",
                [0.5f32, -2.0]
                    .iter()
                    .flat_map(|x| x.to_le_bytes())
                    .collect(),
                ArrayData::F32(vec![0.5, -2.0]),
            ),
            (
                "<f8",
                [0.5f64, -2.0]
                    .iter()
                    .flat_map(|x| x.to_le_bytes())
                    .collect(),
                ArrayData::F64(vec![0.5, -2.0]),
            ),
        ];
        for (dtype, bytes, want) in cases {
            let got = decode(&py_ndarray(dtype, &[2], &bytes)).unwrap();
            assert_eq!(
                got,
                Item::Array(NdArray::new(vec![2], want).unwrap()),
                "{dtype}"
            );
        }
    }

    #[test]
    fn rejects_big_endian_and_unknown_dtypes() {
        let err = decode(&py_ndarray(">f4", &[1], &[0, 0, 0, 0])).unwrap_err();
        assert_eq!(err, CodecError::BigEndian(">f4".into()));
        assert!(err.to_string().contains("little-endian"));
        assert!(matches!(
            decode(&py_ndarray("<c8", &[1], &[0; 8])),
            Err(CodecError::UnsupportedDtype(_))
        ));
        assert!(matches!(
            decode(&py_ndarray("<U4", &[1], &[0; 16])),
            Err(CodecError::UnsupportedDtype(_))
        ));
        assert!(matches!(
            decode(&py_ndarray("<f2", &[1], &[0; 2])),
            Err(CodecError::UnsupportedDtype(_))
        ));
        // Byte order is irrelevant for single bytes: numpy accepts '>u1' and so do we.
        assert!(decode(&py_ndarray(">u1", &[1], &[3])).is_ok());
    }

    #[test]
    fn rejects_wrong_data_length() {
        let err = decode(&py_ndarray("<f4", &[2, 3], &[0; 20])).unwrap_err();
        assert!(
            matches!(
                err,
                CodecError::DataLength {
                    expected: 24,
                    got: 20,
                    ..
                }
            ),
            "{err}"
        );
        // numpy would accept a longer buffer; we do not.
        assert!(decode(&py_ndarray("<f4", &[1], &[0; 8])).is_err());
    }

    #[test]
    fn rejects_huge_shapes_without_allocating() {
        let err = decode(&py_ndarray(
            "<f8",
            &[60000, 60000, 60000, 60000, 60000],
            &[],
        ))
        .unwrap_err();
        assert!(matches!(err, CodecError::ShapeOverflow(_)), "{err}");
    }

    #[test]
    fn rejects_invalid_bools_and_bad_maps() {
        assert_eq!(
            decode(&py_ndarray("|b1", &[1], &[2])).unwrap_err(),
            CodecError::InvalidBool(2)
        );
        // data as str: openpi raises TypeError.
        let mut m = vec![0x84, 0xc4, 11];
        m.extend(b"__ndarray__");
        m.extend([0xc3, 0xc4, 4]);
        m.extend(b"data");
        m.extend(fixstr("ab"));
        m.extend([0xc4, 5]);
        m.extend(b"dtype");
        m.extend(fixstr("|u1"));
        m.extend([0xc4, 5]);
        m.extend(b"shape");
        m.extend([0x91, 2]);
        assert!(matches!(decode(&m), Err(CodecError::InvalidArrayMap(_))));
        // Missing shape.
        let mut m = vec![0x83, 0xc4, 11];
        m.extend(b"__ndarray__");
        m.extend([0xc3, 0xc4, 4]);
        m.extend(b"data");
        m.extend([0xc4, 1, 9, 0xc4, 5]);
        m.extend(b"dtype");
        m.extend(fixstr("|u1"));
        assert!(matches!(decode(&m), Err(CodecError::InvalidArrayMap(_))));
    }

    #[test]
    fn str_keyed_ndarray_stays_a_map() {
        // openpi's decoder only recognises bin keys; a str-keyed "array" is a plain dict.
        let mut m = vec![0x81];
        m.extend(fixstr("__ndarray__"));
        m.push(0xc3);
        let Item::Map(d) = decode(&m).unwrap() else {
            panic!()
        };
        assert!(d.looks_like_str_keyed_ndarray());
    }

    #[test]
    fn decodes_numpy_scalars_as_0d_arrays() {
        let mut m = vec![0x83, 0xc4, 13];
        m.extend(b"__npgeneric__");
        m.extend([0xc3, 0xc4, 4]);
        m.extend(b"data");
        m.push(0x05);
        m.extend([0xc4, 5]);
        m.extend(b"dtype");
        m.extend(fixstr("<i8"));
        let Item::Array(a) = decode(&m).unwrap() else {
            panic!()
        };
        assert_eq!(a.shape(), &[] as &[usize]);
        assert_eq!(a.data(), &ArrayData::I64(vec![5]));

        let mut m = vec![0x83, 0xc4, 13];
        m.extend(b"__npgeneric__");
        m.extend([0xc3, 0xc4, 4]);
        m.extend(b"data");
        m.push(0xc3);
        m.extend([0xc4, 5]);
        m.extend(b"dtype");
        m.extend(fixstr("|b1"));
        assert_eq!(
            decode(&m).unwrap(),
            Item::Array(NdArray::new(vec![], ArrayData::Bool(vec![true])).unwrap())
        );
    }

    #[test]
    fn rejects_garbage_truncation_and_trailing_bytes() {
        // rmpv reads the reserved marker 0xc1 as nil (msgpack-python raises); either way no map.
        assert!(decode_map(&[0xc1]).is_err());
        assert!(matches!(decode(&[0xdc]), Err(CodecError::Malformed(_))));
        assert!(matches!(decode(&[]), Err(CodecError::Malformed(_))));
        let full = py_ndarray("|u1", &[4], &[1, 2, 3, 4]);
        for cut in 0..full.len() {
            assert!(decode(&full[..cut]).is_err(), "cut at {cut}");
        }
        let mut extra = full.clone();
        extra.push(0xc0);
        assert_eq!(decode(&extra).unwrap_err(), CodecError::TrailingBytes(1));
        assert!(matches!(
            decode_map(&[0x93, 1, 2, 3]),
            Err(CodecError::NotAMap("list"))
        ));
        // Deep nesting is cut off instead of recursing without bound.
        let deep = vec![0x91; 10_000];
        assert!(decode(&deep).is_err());
        // A map32 header claiming 4 billion entries must not allocate them up front.
        assert!(decode(&[0xdf, 0xff, 0xff, 0xff, 0xff]).is_err());
    }

    #[test]
    fn json_conversion_keeps_ints_and_floats() {
        let j = serde_json::json!({"a": 1, "b": -2, "c": 0.5, "d": [true, null, "x"]});
        let v = json_to_value(&j);
        let Item::Map(d) = decode(&pack(&v)).unwrap() else {
            panic!()
        };
        assert_eq!(d.get("a"), Some(&Item::Int(1)));
        assert_eq!(d.get("b"), Some(&Item::Int(-2)));
        assert_eq!(d.get("c"), Some(&Item::Float(0.5)));
        assert_eq!(
            d.get("d"),
            Some(&Item::List(vec![
                Item::Bool(true),
                Item::Nil,
                Item::Str("x".into())
            ]))
        );
    }
}
