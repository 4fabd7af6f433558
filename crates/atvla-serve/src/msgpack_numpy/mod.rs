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
//! Hostile frames: the decoder is hand-written over the frame's bytes (no recursion deeper than
//! [`MAX_DEPTH`], at most [`MAX_VALUES`] values) and refuses every declared length the remaining bytes
//! cannot hold before allocating, so what it allocates is bounded by [`decode_allocation_bound`] of the
//! frame length; every refusal is a [`CodecError`] that says what was wrong and where. The fuzz test
//! `tests/fuzz_wire.rs` checks this on random and mutated LIBERO frames (10⁵ cases by default); a
//! longer campaign: `ATVLA_FUZZ_CASES=10000000 cargo test --release -p atvla-serve --test fuzz_wire`
//! (`ATVLA_FUZZ_SEED` picks another seed).
//!
//! Encoding writes keys in the order openpi's `pack_array` does (`__ndarray__`, `data`, `dtype`, `shape`),
//! so a reply is byte-identical to what openpi's Packer would produce for the same arrays.

use std::fmt;

mod decode;
mod encode;

pub use decode::{decode, decode_allocation_bound, decode_map};
pub use encode::{json_to_value, ndarray_value, pack};

/// Nesting depth (arrays and maps) accepted by the decoder. Observations are at most 3 levels deep
/// (top-level map → `images` map → ndarray map); 64 leaves room for odd clients while keeping the
/// recursion shallow.
pub const MAX_DEPTH: usize = 64;

/// msgpack values (map keys included) accepted in one message. A LIBERO observation has about 40;
/// a 256×256×3 image sent as nested lists (which the adapter then refuses by name) has 196,608. The
/// cap bounds the decoded tree, which costs one [`Item`] (64 bytes) per value however short the value
/// is on the wire.
pub const MAX_VALUES: usize = 1 << 18;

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
    /// The frame ends in the middle of a value.
    #[error(
        "malformed msgpack: truncated: the {frame_len}-byte frame ends inside {what} at byte {at}"
    )]
    Truncated {
        /// The field being read.
        what: &'static str,
        /// Offset where it starts.
        at: usize,
        /// Length of the whole frame.
        frame_len: usize,
    },
    /// A str/bin/ext/array/map header declares more than the rest of the frame can hold. Refused
    /// before anything is allocated for it.
    #[error(
        "malformed msgpack: the {what} at byte {at} declares {declared} entries/bytes but only {remaining} bytes remain"
    )]
    LengthExceedsFrame {
        /// The kind of value (`bin`, `str`, `array`, …).
        what: &'static str,
        /// The declared byte or entry count.
        declared: u64,
        /// Offset of the value's marker.
        at: usize,
        /// Bytes left in the frame after its header.
        remaining: usize,
    },
    /// Arrays and maps nested deeper than [`MAX_DEPTH`].
    #[error("msgpack nesting deeper than {0} levels")]
    TooDeep(usize),
    /// More than [`MAX_VALUES`] values in one message.
    #[error("more than {0} msgpack values in one message")]
    TooManyValues(usize),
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
    /// Builds an array, checking that the element count matches the shape (`[]` holds one element;
    /// a zero dimension makes it empty whatever the others are).
    pub fn new(shape: Vec<usize>, data: ArrayData) -> Result<Self, CodecError> {
        let expected = if shape.contains(&0) {
            Some(0)
        } else {
            shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d))
        };
        let expected = expected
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

#[cfg(test)]
mod tests {
    use super::*;
    use rmpv::Value;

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
        // openpi-client 0.1.2 `msgpack_numpy.packb({"actions": a})` for 10×7 f32 actions: `82 a7 "actions" 84 c4 0b "__ndarray__" c3 c4 04 "data" c5 01 18 <280 bytes>
        // c4 05 "dtype" a3 "<f4" c4 05 "shape" 92 0a 07 …`.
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
        // The reserved marker 0xc1 (msgpack-python raises too).
        let err = decode_map(&[0xc1]).unwrap_err();
        assert!(err.to_string().contains("reserved marker 0xc1"), "{err}");
        assert!(matches!(
            decode(&[0xdc]),
            Err(CodecError::Truncated {
                what: "array length",
                at: 1,
                frame_len: 1
            })
        ));
        assert!(matches!(decode(&[]), Err(CodecError::Truncated { .. })));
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
        assert_eq!(decode(&deep).unwrap_err(), CodecError::TooDeep(MAX_DEPTH));
        let mut ok = vec![0x91; MAX_DEPTH];
        ok.push(0xc0);
        assert!(decode(&ok).is_ok());
        // A map32 header claiming 4 billion entries is refused before anything is reserved for them.
        assert_eq!(
            decode(&[0xdf, 0xff, 0xff, 0xff, 0xff]).unwrap_err(),
            CodecError::LengthExceedsFrame {
                what: "map",
                declared: u32::MAX as u64,
                at: 0,
                remaining: 0
            }
        );
    }

    #[test]
    fn twenty_byte_frame_declaring_4_gib_is_refused_by_name() {
        // {"a": bin32 of 0xffff_ffff bytes} followed by 11 bytes of "payload": 20 bytes in all.
        let mut frame = vec![0x81, 0xa1, b'a', 0xc6, 0xff, 0xff, 0xff, 0xff];
        frame.extend([0u8; 12]);
        assert_eq!(frame.len(), 20);
        let err = decode(&frame).unwrap_err();
        assert_eq!(
            err,
            CodecError::LengthExceedsFrame {
                what: "bin",
                declared: u32::MAX as u64,
                at: 3,
                remaining: 12
            }
        );
        assert!(err.to_string().contains("declares 4294967295"), "{err}");
        // The same through an ndarray shape: 65536×65536 u8 with no data.
        let err = decode(&py_ndarray("|u1", &[65535, 65535], &[])).unwrap_err();
        assert!(
            matches!(
                err,
                CodecError::DataLength {
                    got: 0,
                    expected: 4_294_836_225,
                    ..
                }
            ),
            "{err}"
        );
        // And an array32 header that announces 4 billion elements.
        let mut frame = vec![0x81, 0xa1, b'a', 0xdd, 0xff, 0xff, 0xff, 0xff];
        frame.extend([0xc0u8; 12]);
        assert!(matches!(
            decode(&frame),
            Err(CodecError::LengthExceedsFrame { what: "array", .. })
        ));
    }

    #[test]
    fn value_count_is_capped() {
        let n = MAX_VALUES as u32;
        let mut frame = vec![0xdd];
        frame.extend(n.to_be_bytes());
        frame.extend(std::iter::repeat_n(0xc0, n as usize));
        // n nils plus the array itself.
        assert_eq!(
            decode(&frame).unwrap_err(),
            CodecError::TooManyValues(MAX_VALUES)
        );
        let mut frame = vec![0xdd];
        frame.extend((n - 1).to_be_bytes());
        frame.extend(std::iter::repeat_n(0xc0, n as usize - 1));
        assert!(decode(&frame).is_ok());
    }

    #[test]
    fn all_integer_and_float_widths_decode() {
        let cases: Vec<(Vec<u8>, Item)> = vec![
            (vec![0x7f], Item::Int(127)),
            (vec![0xe0], Item::Int(-32)),
            (vec![0xcc, 0xff], Item::Int(255)),
            (vec![0xcd, 0x01, 0x00], Item::Int(256)),
            (
                vec![0xce, 0xff, 0xff, 0xff, 0xff],
                Item::Int(u32::MAX as i128),
            ),
            (
                vec![0xcf, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff],
                Item::Int(u64::MAX as i128),
            ),
            (vec![0xd0, 0x80], Item::Int(-128)),
            (vec![0xd1, 0x80, 0x00], Item::Int(-32768)),
            (vec![0xd2, 0x80, 0, 0, 0], Item::Int(i32::MIN as i128)),
            (
                vec![0xd3, 0x80, 0, 0, 0, 0, 0, 0, 0],
                Item::Int(i64::MIN as i128),
            ),
            (vec![0xca, 0x3f, 0x00, 0, 0], Item::Float(0.5)),
            (vec![0xcb, 0x3f, 0xe0, 0, 0, 0, 0, 0, 0], Item::Float(0.5)),
            (vec![0xd9, 1, b'x'], Item::Str("x".into())),
            (vec![0xda, 0, 1, b'x'], Item::Str("x".into())),
            (vec![0xdb, 0, 0, 0, 1, b'x'], Item::Str("x".into())),
            (vec![0xc5, 0, 1, 7], Item::Bin(vec![7])),
            (vec![0xdc, 0, 1, 0xc2], Item::List(vec![Item::Bool(false)])),
            (
                vec![0xde, 0, 1, 1, 2],
                Item::Map(Dict(vec![(Item::Int(1), Item::Int(2))])),
            ),
        ];
        for (bytes, want) in cases {
            assert_eq!(decode(&bytes).unwrap(), want, "{bytes:02x?}");
        }
        assert_eq!(decode(&[0xd4, 5, 0]).unwrap_err(), CodecError::ExtType(5));
        assert_eq!(
            decode(&[0xc7, 1, 3, 0]).unwrap_err(),
            CodecError::ExtType(3)
        );
        assert!(matches!(
            decode(&[0xc9, 0xff, 0xff, 0xff, 0xff, 3]),
            Err(CodecError::LengthExceedsFrame { what: "ext", .. })
        ));
        assert_eq!(
            decode(&[0xa2, 0xff, 0xfe]).unwrap_err(),
            CodecError::InvalidUtf8
        );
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
