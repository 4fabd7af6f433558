//! Decoding: msgpack bytes → [`Item`]s, numpy arrays rebuilt, every declared length checked
//! against the bytes left before anything is allocated.

use super::*;

/// Decodes one msgpack value with numpy arrays recognised.
///
/// Every length the frame declares (str/bin/ext byte counts, array and map entry counts) is checked
/// against the bytes that remain *before* anything is allocated for it, so a short frame cannot make
/// the decoder reserve memory it announces but does not carry; the peak allocation stays below
/// [`decode_allocation_bound`] of the frame length.
pub fn decode(bytes: &[u8]) -> Result<Item, CodecError> {
    let mut rd = Reader {
        buf: bytes,
        pos: 0,
        values: 0,
    };
    let item = rd.value(0)?;
    if rd.pos != bytes.len() {
        return Err(CodecError::TrailingBytes(bytes.len() - rd.pos));
    }
    Ok(item)
}

/// Decodes a msgpack value that must be a map (an observation).
pub fn decode_map(bytes: &[u8]) -> Result<Dict, CodecError> {
    match decode(bytes)? {
        Item::Map(d) => Ok(d),
        other => Err(CodecError::NotAMap(other.type_name())),
    }
}

/// Upper bound on the bytes [`decode`] holds allocated at once for a frame of `frame_len` bytes.
///
/// Why it holds: bin/str payloads are copied at most once (≤ `frame_len`) and an ndarray's elements
/// are converted from that copy once more (same byte count); every other value costs at least one
/// frame byte and occupies one [`Item`] slot in its parent (plus 8 bytes when it is a shape
/// dimension), with at most 3 slots per value while a `Vec` doubles (old and new buffer). Values are
/// capped at [`MAX_VALUES`].
pub fn decode_allocation_bound(frame_len: usize) -> usize {
    let values = frame_len.min(MAX_VALUES);
    let per_value = 3 * (std::mem::size_of::<Item>() + std::mem::size_of::<usize>());
    frame_len
        .saturating_mul(2)
        .saturating_add(values.saturating_mul(per_value))
        // Error messages and the odd small buffer.
        .saturating_add(64 << 10)
}

/// A cursor over one frame. `values` counts decoded values against [`MAX_VALUES`].
struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    values: usize,
}

impl<'a> Reader<'a> {
    fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    /// The next `n` bytes; `what` names the field for the error.
    fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], CodecError> {
        if n > self.remaining() {
            return Err(CodecError::Truncated {
                what,
                at: self.pos,
                frame_len: self.buf.len(),
            });
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn be<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], CodecError> {
        let mut out = [0u8; N];
        out.copy_from_slice(self.take(N, what)?);
        Ok(out)
    }

    /// A declared length of `unit`-byte-minimum elements, refused when the rest of the frame cannot
    /// hold it (before anything is allocated for it).
    fn length(
        &self,
        declared: u64,
        unit: u64,
        what: &'static str,
        at: usize,
    ) -> Result<usize, CodecError> {
        let remaining = self.remaining();
        match declared.checked_mul(unit) {
            Some(need) if need <= remaining as u64 => Ok(declared as usize),
            _ => Err(CodecError::LengthExceedsFrame {
                what,
                declared,
                at,
                remaining,
            }),
        }
    }

    fn len_field(&mut self, width: usize, what: &'static str) -> Result<u64, CodecError> {
        Ok(match width {
            1 => u64::from(self.be::<1>(what)?[0]),
            2 => u64::from(u16::from_be_bytes(self.be(what)?)),
            _ => u64::from(u32::from_be_bytes(self.be(what)?)),
        })
    }

    fn bytes(&mut self, len: u64, what: &'static str, at: usize) -> Result<&'a [u8], CodecError> {
        let n = self.length(len, 1, what, at)?;
        self.take(n, what)
    }

    fn str(&mut self, len: u64, at: usize) -> Result<Item, CodecError> {
        let b = self.bytes(len, "str", at)?;
        Ok(Item::Str(
            std::str::from_utf8(b)
                .map_err(|_| CodecError::InvalidUtf8)?
                .to_owned(),
        ))
    }

    fn value(&mut self, depth: usize) -> Result<Item, CodecError> {
        self.values += 1;
        if self.values > MAX_VALUES {
            return Err(CodecError::TooManyValues(MAX_VALUES));
        }
        let at = self.pos;
        let marker = self.be::<1>("a value")?[0];
        Ok(match marker {
            0x00..=0x7f => Item::Int(i128::from(marker)),
            0xe0..=0xff => Item::Int(i128::from(marker as i8)),
            0xc0 => Item::Nil,
            0xc2 => Item::Bool(false),
            0xc3 => Item::Bool(true),
            0xcc => Item::Int(i128::from(self.be::<1>("uint8")?[0])),
            0xcd => Item::Int(i128::from(u16::from_be_bytes(self.be("uint16")?))),
            0xce => Item::Int(i128::from(u32::from_be_bytes(self.be("uint32")?))),
            0xcf => Item::Int(i128::from(u64::from_be_bytes(self.be("uint64")?))),
            0xd0 => Item::Int(i128::from(i8::from_be_bytes(self.be("int8")?))),
            0xd1 => Item::Int(i128::from(i16::from_be_bytes(self.be("int16")?))),
            0xd2 => Item::Int(i128::from(i32::from_be_bytes(self.be("int32")?))),
            0xd3 => Item::Int(i128::from(i64::from_be_bytes(self.be("int64")?))),
            0xca => Item::Float(f64::from(f32::from_be_bytes(self.be("float32")?))),
            0xcb => Item::Float(f64::from_be_bytes(self.be("float64")?)),
            0xa0..=0xbf => self.str(u64::from(marker & 0x1f), at)?,
            0xd9..=0xdb => {
                let len = self.len_field(1 << (marker - 0xd9), "str length")?;
                self.str(len, at)?
            }
            0xc4..=0xc6 => {
                let len = self.len_field(1 << (marker - 0xc4), "bin length")?;
                Item::Bin(self.bytes(len, "bin", at)?.to_vec())
            }
            0x90..=0x9f => self.list(u64::from(marker & 0x0f), depth, at)?,
            0xdc | 0xdd => {
                let len = self.len_field(2 << (marker - 0xdc), "array length")?;
                self.list(len, depth, at)?
            }
            0x80..=0x8f => self.map(u64::from(marker & 0x0f), depth, at)?,
            0xde | 0xdf => {
                let len = self.len_field(2 << (marker - 0xde), "map length")?;
                self.map(len, depth, at)?
            }
            0xd4..=0xd8 | 0xc7..=0xc9 => {
                if marker <= 0xc9 {
                    let len = self.len_field(1 << (marker - 0xc7), "ext length")?;
                    self.length(len, 1, "ext", at)?;
                }
                return Err(CodecError::ExtType(i8::from_be_bytes(self.be("ext type")?)));
            }
            // 0xc1 is reserved: never written by a msgpack encoder (msgpack-python raises too).
            _ => {
                return Err(CodecError::Malformed(format!(
                    "reserved marker {marker:#04x} at byte {at}"
                )))
            }
        })
    }

    fn enter(&self, depth: usize) -> Result<usize, CodecError> {
        if depth >= MAX_DEPTH {
            return Err(CodecError::TooDeep(MAX_DEPTH));
        }
        Ok(depth + 1)
    }

    fn list(&mut self, len: u64, depth: usize, at: usize) -> Result<Item, CodecError> {
        let depth = self.enter(depth)?;
        // Every element takes at least one byte.
        let n = self.length(len, 1, "array", at)?;
        let mut items = Vec::new();
        for _ in 0..n {
            items.push(self.value(depth)?);
        }
        Ok(Item::List(items))
    }

    fn map(&mut self, len: u64, depth: usize, at: usize) -> Result<Item, CodecError> {
        let depth = self.enter(depth)?;
        // Every entry takes at least two bytes (key and value).
        let n = self.length(len, 2, "map", at)?;
        let mut pairs = Vec::new();
        for _ in 0..n {
            let k = self.value(depth)?;
            let v = self.value(depth)?;
            pairs.push((k, v));
        }
        // Bottom-up like openpi's `object_hook`: the entries are decoded before the map is rebuilt.
        if has_bin_key(&pairs, b"__ndarray__") {
            Ok(Item::Array(ndarray_from_pairs(pairs)?))
        } else if has_bin_key(&pairs, b"__npgeneric__") {
            Ok(Item::Array(npgeneric_from_pairs(&pairs)?))
        } else {
            Ok(Item::Map(Dict(pairs)))
        }
    }
}

fn has_bin_key(pairs: &[(Item, Item)], key: &[u8]) -> bool {
    pairs
        .iter()
        .any(|(k, _)| matches!(k, Item::Bin(b) if b.as_slice() == key))
}

fn bin_field_index(pairs: &[(Item, Item)], key: &str) -> Option<usize> {
    pairs
        .iter()
        .position(|(k, _)| matches!(k, Item::Bin(b) if b.as_slice() == key.as_bytes()))
}

fn bin_field<'p>(pairs: &'p [(Item, Item)], key: &str) -> Option<&'p Item> {
    bin_field_index(pairs, key).map(|i| &pairs[i].1)
}

fn dtype_field(pairs: &[(Item, Item)]) -> Result<DType, CodecError> {
    // openpi writes dtype as str; numpy also accepts bytes, so we do too.
    match bin_field(pairs, "dtype") {
        Some(Item::Str(s)) => DType::parse(s),
        Some(Item::Bin(b)) => {
            DType::parse(std::str::from_utf8(b).map_err(|_| CodecError::InvalidUtf8)?)
        }
        Some(other) => Err(CodecError::InvalidArrayMap(format!(
            "'dtype' must be a str, got {}",
            other.type_name()
        ))),
        None => Err(CodecError::InvalidArrayMap("missing b'dtype'".into())),
    }
}

fn ndarray_from_pairs(mut pairs: Vec<(Item, Item)>) -> Result<NdArray, CodecError> {
    let dtype = dtype_field(&pairs)?;
    let shape_items = match bin_field(&pairs, "shape") {
        Some(Item::List(items)) => items,
        Some(other) => {
            return Err(CodecError::InvalidArrayMap(format!(
                "'shape' must be an array of ints, got {}",
                other.type_name()
            )))
        }
        None => return Err(CodecError::InvalidArrayMap("missing b'shape'".into())),
    };
    let mut shape = Vec::with_capacity(shape_items.len());
    for d in shape_items {
        match d {
            Item::Int(i) => match u64::try_from(*i) {
                Ok(d) => shape.push(d),
                Err(_) => {
                    return Err(CodecError::InvalidArrayMap(format!(
                        "negative dimension {i} in 'shape'"
                    )))
                }
            },
            other => {
                return Err(CodecError::InvalidArrayMap(format!(
                    "'shape' must be an array of ints, got an element of type {}",
                    other.type_name()
                )))
            }
        }
    }
    let data_index = match bin_field_index(&pairs, "data") {
        Some(i) => i,
        None => return Err(CodecError::InvalidArrayMap("missing b'data'".into())),
    };
    let data = match std::mem::replace(&mut pairs[data_index].1, Item::Nil) {
        Item::Bin(b) => b,
        other => {
            return Err(CodecError::InvalidArrayMap(format!(
                "'data' must be bin, got {}",
                other.type_name()
            )))
        }
    };
    // The shape is checked against the bytes that arrived before any element storage exists. A zero
    // dimension makes the array empty whatever the others are (numpy agrees), so it cannot overflow.
    let count = if shape.contains(&0) {
        Some(0)
    } else {
        shape
            .iter()
            .try_fold(1u64, |acc, &d| acc.checked_mul(d))
            .and_then(|n| n.checked_mul(dtype.itemsize() as u64))
    };
    let count = count
        .filter(|&n| usize::try_from(n).is_ok())
        .ok_or_else(|| CodecError::ShapeOverflow(shape.clone()))?;
    let shape: Vec<usize> = shape.iter().map(|&d| d as usize).collect();
    if count != data.len() as u64 {
        return Err(CodecError::DataLength {
            shape,
            dtype: dtype.numpy_str(),
            expected: count as usize,
            got: data.len(),
        });
    }
    let data = match dtype {
        // The wire bytes are the elements: keep the buffer instead of copying it.
        DType::U8 => ArrayData::U8(data),
        _ => ArrayData::from_le_bytes(dtype, &data)?,
    };
    NdArray::new(shape, data)
}

fn npgeneric_from_pairs(pairs: &[(Item, Item)]) -> Result<NdArray, CodecError> {
    let dtype = dtype_field(pairs)?;
    let item = bin_field(pairs, "data")
        .ok_or_else(|| CodecError::InvalidArrayMap("missing b'data'".into()))?;
    let bad = || {
        CodecError::InvalidArrayMap(format!(
            "numpy scalar of dtype {dtype} cannot hold a {}",
            item.type_name()
        ))
    };
    let data = match (dtype, item) {
        (DType::Bool, Item::Bool(b)) => ArrayData::Bool(vec![*b]),
        (DType::U8, Item::Int(i)) => ArrayData::U8(vec![u8::try_from(*i).map_err(|_| bad())?]),
        (DType::I32, Item::Int(i)) => ArrayData::I32(vec![i32::try_from(*i).map_err(|_| bad())?]),
        (DType::I64, Item::Int(i)) => ArrayData::I64(vec![i64::try_from(*i).map_err(|_| bad())?]),
        // msgpack f32 values were widened exactly, so narrowing back is lossless.
        (DType::F32, Item::Float(x)) => ArrayData::F32(vec![*x as f32]),
        (DType::F64, Item::Float(x)) => ArrayData::F64(vec![*x]),
        _ => return Err(bad()),
    };
    NdArray::new(vec![], data)
}
