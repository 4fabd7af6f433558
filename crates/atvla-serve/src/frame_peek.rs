//! Reads an image's ndarray header (`shape`, `dtype`) straight from a raw msgpack frame, without
//! decoding the frame or touching the pixel bytes, so oversized images are refused by name before
//! [`crate::msgpack_numpy::decode_map`] copies them (the embodiment's `image.max_image_pixels`).
//!
//! This is a peek, not a parser: it only walks maps to the key it is asked for, skipping every other
//! value by its length prefix (no allocation, no recursion, at most [`MAX_PEEK_VALUES`] values), and
//! it gives up (`None`) on anything unexpected. The decoder stays the authority on malformed input.

use atvla_embodiment::KeyPath;

/// Values the peek skips before giving up (a LIBERO observation has about 40).
pub const MAX_PEEK_VALUES: u64 = 1 << 18;

/// An ndarray's header as it appears on the wire.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ArrayHeader {
    /// `shape`.
    pub shape: Vec<usize>,
    /// `dtype` (numpy `dtype.str`, e.g. `|u1`).
    pub dtype: String,
}

/// The header of the ndarray at `key` of the top-level map in `frame`, if there is one.
pub fn array_header(frame: &[u8], key: &KeyPath) -> Option<ArrayHeader> {
    let mut r = Reader {
        buf: frame,
        pos: 0,
        budget: MAX_PEEK_VALUES,
    };
    for part in &key.0 {
        let Head::Map(n) = r.head()? else {
            return None;
        };
        r.find_str_key(n, part.as_bytes())?;
    }
    let Head::Map(n) = r.head()? else {
        return None;
    };
    let (mut shape, mut dtype, mut is_ndarray) = (None, None, false);
    for _ in 0..n {
        let k = r.head()?;
        match k {
            Head::Bin(b"__ndarray__") => {
                is_ndarray = true;
                let v = r.head()?;
                r.skip_contents(&v)?;
            }
            Head::Bin(b"shape") => {
                let Head::Array(d) = r.head()? else {
                    return None;
                };
                // Images have three dims; a long shape is left to the decoder and the adapter.
                if d > 8 {
                    return None;
                }
                let mut dims = Vec::with_capacity(d as usize);
                for _ in 0..d {
                    let Head::Uint(x) = r.head()? else {
                        return None;
                    };
                    dims.push(usize::try_from(x).ok()?);
                }
                shape = Some(dims);
            }
            Head::Bin(b"dtype") => match r.head()? {
                Head::Str(s) | Head::Bin(s) => dtype = Some(String::from_utf8(s.to_vec()).ok()?),
                _ => return None,
            },
            other => {
                r.skip_contents(&other)?;
                let v = r.head()?;
                r.skip_contents(&v)?;
            }
        }
    }
    if !is_ndarray {
        return None;
    }
    Some(ArrayHeader {
        shape: shape?,
        dtype: dtype?,
    })
}

/// One msgpack value's header; str/bin payloads are borrowed, containers give their entry count.
enum Head<'a> {
    Scalar,
    Uint(u64),
    Str(&'a [u8]),
    Bin(&'a [u8]),
    Array(u64),
    Map(u64),
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    budget: u64,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let end = self.pos.checked_add(n)?;
        let s = self.buf.get(self.pos..end)?;
        self.pos = end;
        Some(s)
    }

    fn uint(&mut self, n: usize) -> Option<u64> {
        Some(
            self.take(n)?
                .iter()
                .fold(0u64, |acc, &b| (acc << 8) | b as u64),
        )
    }

    /// Reads one value's header (and a str/bin/ext payload).
    fn head(&mut self) -> Option<Head<'a>> {
        self.budget = self.budget.checked_sub(1)?;
        let m = *self.take(1)?.first()?;
        let len = |r: &mut Self, n| r.uint(n).and_then(|l| usize::try_from(l).ok());
        Some(match m {
            0x00..=0x7f => Head::Uint(m as u64),
            0x80..=0x8f => Head::Map((m & 0x0f) as u64),
            0x90..=0x9f => Head::Array((m & 0x0f) as u64),
            0xa0..=0xbf => Head::Str(self.take((m & 0x1f) as usize)?),
            0xc0 | 0xc2 | 0xc3 | 0xe0..=0xff => Head::Scalar,
            0xc4..=0xc6 => {
                let n = len(self, 1 << (m - 0xc4))?;
                Head::Bin(self.take(n)?)
            }
            0xc7..=0xc9 => {
                let n = len(self, 1 << (m - 0xc7))?;
                self.take(n.checked_add(1)?)?;
                Head::Scalar
            }
            0xca => self.take(4).map(|_| Head::Scalar)?,
            0xcb => self.take(8).map(|_| Head::Scalar)?,
            0xcc..=0xcf => Head::Uint(self.uint(1 << (m - 0xcc))?),
            0xd0..=0xd3 => {
                // A signed int is a valid dim only when non-negative.
                let n = 1usize << (m - 0xd0);
                let raw = self.uint(n)?;
                let neg = raw >> (n * 8 - 1) & 1 == 1;
                if neg {
                    Head::Scalar
                } else {
                    Head::Uint(raw)
                }
            }
            0xd4..=0xd8 => self
                .take(1 + (1usize << (m - 0xd4)))
                .map(|_| Head::Scalar)?,
            0xd9..=0xdb => {
                let n = len(self, 1 << (m - 0xd9))?;
                Head::Str(self.take(n)?)
            }
            0xdc | 0xdd => Head::Array(self.uint(if m == 0xdc { 2 } else { 4 })?),
            0xde | 0xdf => Head::Map(self.uint(if m == 0xde { 2 } else { 4 })?),
            0xc1 => return None,
        })
    }

    /// Skips the entries of a container whose header was just read.
    fn skip_contents(&mut self, h: &Head<'_>) -> Option<()> {
        let mut pending = match *h {
            Head::Array(n) => n,
            Head::Map(n) => n.checked_mul(2)?,
            _ => 0,
        };
        while pending > 0 {
            // Every value takes at least one byte: more pending values than bytes is malformed.
            if pending > (self.buf.len() - self.pos) as u64 {
                return None;
            }
            pending -= 1;
            match self.head()? {
                Head::Array(n) => pending = pending.checked_add(n)?,
                Head::Map(n) => pending = pending.checked_add(n.checked_mul(2)?)?,
                _ => {}
            }
        }
        Some(())
    }

    /// In a map of `n` entries whose header was just read, advances to the value of str key `want`.
    fn find_str_key(&mut self, n: u64, want: &[u8]) -> Option<()> {
        for _ in 0..n {
            let k = self.head()?;
            if matches!(k, Head::Str(s) if s == want) {
                return Some(());
            }
            self.skip_contents(&k)?;
            let v = self.head()?;
            self.skip_contents(&v)?;
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgpack_numpy::{ndarray_value, pack, NdArray};
    use rmpv::Value;

    fn frame(entries: Vec<(Value, Value)>) -> Vec<u8> {
        pack(&Value::Map(entries))
    }

    fn image(shape: &[usize]) -> Value {
        let n = shape.iter().product();
        ndarray_value(
            &NdArray::new(
                shape.to_vec(),
                crate::msgpack_numpy::ArrayData::U8(vec![0; n]),
            )
            .unwrap(),
        )
    }

    #[test]
    fn finds_top_level_and_nested_headers() {
        let f = frame(vec![
            (Value::from("prompt"), Value::from("x")),
            (
                Value::from("observation/state"),
                Value::Array(vec![Value::from(1.5), Value::Nil, Value::Map(vec![])]),
            ),
            (Value::from("observation/image"), image(&[4, 5, 3])),
            (
                Value::from("images"),
                Value::Map(vec![(Value::from("cam_high"), image(&[3, 2, 7]))]),
            ),
        ]);
        assert_eq!(
            array_header(&f, &KeyPath::key("observation/image")),
            Some(ArrayHeader {
                shape: vec![4, 5, 3],
                dtype: "|u1".into()
            })
        );
        assert_eq!(
            array_header(&f, &KeyPath::path(&["images", "cam_high"])).map(|h| h.shape),
            Some(vec![3, 2, 7])
        );
        assert_eq!(array_header(&f, &KeyPath::key("missing")), None);
        assert_eq!(
            array_header(&f, &KeyPath::key("prompt")),
            None,
            "not an ndarray"
        );
    }

    #[test]
    fn reads_a_huge_header_over_a_tiny_payload() {
        // The shape says 20000 × 20000 × 3, the data is 4 bytes: the peek only reads the header.
        let arr = Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(vec![0; 4])),
            (Value::Binary(b"dtype".to_vec()), Value::from("|u1")),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(vec![Value::from(20000), Value::from(20000), Value::from(3)]),
            ),
        ]);
        let f = frame(vec![(Value::from("observation/image"), arr)]);
        assert_eq!(
            array_header(&f, &KeyPath::key("observation/image")).map(|h| h.shape),
            Some(vec![20000, 20000, 3])
        );
    }

    #[test]
    fn gives_up_on_truncated_or_lying_frames() {
        let f = frame(vec![(Value::from("observation/image"), image(&[4, 5, 3]))]);
        for cut in 0..f.len() {
            // Never panics; a header cut off is not reported.
            let _ = array_header(&f[..cut], &KeyPath::key("observation/image"));
        }
        // A map32 claiming 2^32 - 1 entries in a 6-byte frame.
        let lying = [0xdf, 0xff, 0xff, 0xff, 0xff, 0xc0];
        assert_eq!(array_header(&lying, &KeyPath::key("a")), None);
        // An array32 of 2^32 - 1 values as a skipped value.
        let mut skipped = vec![0x82, 0xa1, b'b', 0xdd, 0xff, 0xff, 0xff, 0xff];
        skipped.extend([0xa1, b'a', 0xc0]);
        assert_eq!(array_header(&skipped, &KeyPath::key("a")), None);
    }
}
