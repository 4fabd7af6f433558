//! Fuzzing the request decoder on stable Rust: what the server runs on every binary frame (the
//! LIBERO adapter's `check_frame` header peek, `msgpack_numpy::decode_map`, then `prepare`) is driven
//! with random bytes and with mutated valid LIBERO requests encoded the way
//! `openpi_client.msgpack_numpy` packs them.
//!
//! Per case: the decoder returns (a panic fails the test; nothing catches it), every refusal is a
//! `CodecError` / `RequestError` whose message names the problem, mutations with a known outcome
//! (truncation, trailing bytes, depth bombs, oversized length fields, shape and dtype edits) get
//! exactly that error, and the bytes held allocated while decoding stay below
//! `decode_allocation_bound(frame length)` (a counting global allocator measures it per thread).
//!
//! Cases: `ATVLA_FUZZ_CASES` (default 100,000); seed: `ATVLA_FUZZ_SEED` (default fixed). A longer
//! campaign: `ATVLA_FUZZ_CASES=10000000 cargo test --release -p atvla-serve --test fuzz_wire`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::time::Instant;

use atvla_serve::msgpack_numpy::{
    decode, decode_allocation_bound, decode_map, CodecError, DType, Item, MAX_DEPTH,
};
use atvla_serve::{Adapter, RequestError};

// ---------------------------------------------------------------------------------------------
// Allocation accounting: bytes live on this thread, and their high-water mark while armed.

struct Counting;

thread_local! {
    static LIVE: Cell<isize> = const { Cell::new(0) };
    static PEAK: Cell<isize> = const { Cell::new(0) };
}

fn note(delta: isize) {
    // try_with: allocations during thread teardown must not touch dead thread-locals.
    let _ = LIVE.try_with(|l| {
        let now = l.get() + delta;
        l.set(now);
        let _ = PEAK.try_with(|p| p.set(p.get().max(now)));
    });
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size() as isize);
        System.alloc(layout)
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size() as isize);
        System.alloc_zeroed(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout);
        note(-(layout.size() as isize));
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        // Counted as a fresh block first: old and new may both exist while it is copied.
        note(new_size as isize);
        let p = System.realloc(ptr, layout, new_size);
        note(-(layout.size() as isize));
        p
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Runs `f` and returns its result with the peak of bytes it held allocated beyond what was live
/// when it started.
fn measured<T>(f: impl FnOnce() -> T) -> (T, usize) {
    let start = LIVE.with(|l| l.get());
    PEAK.with(|p| p.set(start));
    let out = f();
    let peak = PEAK.with(|p| p.get());
    (out, (peak - start).max(0) as usize)
}

// ---------------------------------------------------------------------------------------------
// A deterministic PRNG (SplitMix64): no dev-dependency, same cases on every machine.

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    fn chance(&mut self, num: u64, den: u64) -> bool {
        self.next() % den < num
    }
    fn bytes(&mut self, n: usize) -> Vec<u8> {
        (0..n).map(|_| self.next() as u8).collect()
    }
}

// ---------------------------------------------------------------------------------------------
// A Python-side value and an encoder that writes what msgpack-python (use_bin_type=True) with
// openpi's `pack_array` hook writes, recording where every header is.

#[derive(Clone, Debug)]
enum Py {
    Nil,
    Bool(bool),
    Int(i64),
    F64(f64),
    Str(String),
    Bin(Vec<u8>),
    List(Vec<Py>),
    Dict(Vec<(Py, Py)>),
    /// `pack_array(ndarray)`: `{b"__ndarray__": True, b"data", b"dtype", b"shape"}`.
    Nd {
        dtype: String,
        shape: Vec<i64>,
        data: Vec<u8>,
    },
    /// `pack_array(np.generic)`: `{b"__npgeneric__": True, b"data": item, b"dtype"}`.
    Scalar {
        dtype: String,
        item: Box<Py>,
    },
}

fn s(x: &str) -> Py {
    Py::Str(x.into())
}

fn b(x: &str) -> Py {
    Py::Bin(x.as_bytes().to_vec())
}

/// A header of a length-carrying value: marker offset, length-field offset and width, and kind.
#[derive(Clone, Copy, Debug)]
struct LenField {
    marker: usize,
    field: usize,
    width: usize,
    kind: &'static str,
}

#[derive(Default)]
struct Enc {
    out: Vec<u8>,
    markers: Vec<usize>,
    lens: Vec<LenField>,
}

impl Enc {
    fn header(&mut self, kind: &'static str, len: usize, fix: Option<(u8, usize)>, wide: [u8; 3]) {
        let marker = self.out.len();
        self.markers.push(marker);
        match fix {
            Some((base, max)) if len <= max => self.out.push(base | len as u8),
            _ => {
                // msgpack-python: str8 exists; array/map start at 16-bit.
                let (m, width) = if wide[0] != 0 && len < 256 {
                    (wide[0], 1)
                } else if len < 65536 {
                    (wide[1], 2)
                } else {
                    (wide[2], 4)
                };
                self.out.push(m);
                let field = self.out.len();
                self.out
                    .extend_from_slice(&(len as u32).to_be_bytes()[4 - width..]);
                self.lens.push(LenField {
                    marker,
                    field,
                    width,
                    kind,
                });
            }
        }
    }

    fn int(&mut self, i: i64) {
        self.markers.push(self.out.len());
        match i {
            0..=127 => self.out.push(i as u8),
            -32..=-1 => self.out.push(i as i8 as u8),
            128..=255 => self.out.extend([0xcc, i as u8]),
            256..=65535 => {
                self.out.push(0xcd);
                self.out.extend((i as u16).to_be_bytes());
            }
            65536..=0xffff_ffff => {
                self.out.push(0xce);
                self.out.extend((i as u32).to_be_bytes());
            }
            i if i > 0 => {
                self.out.push(0xcf);
                self.out.extend((i as u64).to_be_bytes());
            }
            -128..=-33 => self.out.extend([0xd0, i as i8 as u8]),
            -32768..=-129 => {
                self.out.push(0xd1);
                self.out.extend((i as i16).to_be_bytes());
            }
            -0x8000_0000..=-32769 => {
                self.out.push(0xd2);
                self.out.extend((i as i32).to_be_bytes());
            }
            _ => {
                self.out.push(0xd3);
                self.out.extend(i.to_be_bytes());
            }
        }
    }

    fn put(&mut self, v: &Py) {
        match v {
            Py::Nil => {
                self.markers.push(self.out.len());
                self.out.push(0xc0)
            }
            Py::Bool(x) => {
                self.markers.push(self.out.len());
                self.out.push(if *x { 0xc3 } else { 0xc2 })
            }
            Py::Int(i) => self.int(*i),
            Py::F64(x) => {
                self.markers.push(self.out.len());
                self.out.push(0xcb);
                self.out.extend(x.to_be_bytes());
            }
            Py::Str(x) => {
                self.header("str", x.len(), Some((0xa0, 31)), [0xd9, 0xda, 0xdb]);
                self.out.extend(x.as_bytes());
            }
            Py::Bin(x) => {
                self.header("bin", x.len(), None, [0xc4, 0xc5, 0xc6]);
                self.out.extend(x);
            }
            Py::List(items) => {
                self.header("array", items.len(), Some((0x90, 15)), [0, 0xdc, 0xdd]);
                for i in items {
                    self.put(i);
                }
            }
            Py::Dict(pairs) => {
                self.header("map", pairs.len(), Some((0x80, 15)), [0, 0xde, 0xdf]);
                for (k, v) in pairs {
                    self.put(k);
                    self.put(v);
                }
            }
            Py::Nd { dtype, shape, data } => self.put(&Py::Dict(vec![
                (b("__ndarray__"), Py::Bool(true)),
                (b("data"), Py::Bin(data.clone())),
                (b("dtype"), s(dtype)),
                (
                    b("shape"),
                    Py::List(shape.iter().map(|&d| Py::Int(d)).collect()),
                ),
            ])),
            Py::Scalar { dtype, item } => self.put(&Py::Dict(vec![
                (b("__npgeneric__"), Py::Bool(true)),
                (b("data"), (**item).clone()),
                (b("dtype"), s(dtype)),
            ])),
        }
    }
}

fn encode(v: &Py) -> Enc {
    let mut e = Enc::default();
    e.put(v);
    e
}

fn pixels(rng: &mut Rng, n: usize) -> Vec<u8> {
    rng.bytes(n)
}

/// A request exactly like openpi's LIBERO example sends (two HWC u8 cameras of `side`², f64 state,
/// prompt); `side` 256 is LIBERO's native render.
fn libero_request(rng: &mut Rng, side: i64) -> Py {
    let n = (side * side * 3) as usize;
    let state: Vec<u8> = (0..8)
        .flat_map(|i| (0.1 * i as f64 - 0.3).to_le_bytes())
        .collect();
    Py::Dict(vec![
        (
            s("observation/image"),
            Py::Nd {
                dtype: "|u1".into(),
                shape: vec![side, side, 3],
                data: pixels(rng, n),
            },
        ),
        (
            s("observation/wrist_image"),
            Py::Nd {
                dtype: "|u1".into(),
                shape: vec![side, side, 3],
                data: pixels(rng, n),
            },
        ),
        (
            s("observation/state"),
            Py::Nd {
                dtype: "<f8".into(),
                shape: vec![8],
                data: state,
            },
        ),
        (
            s("prompt"),
            s("pick up the black bowl between the plate and the ramekin and place it on the plate"),
        ),
    ])
}

/// A variant with the other forms a client may send: CHW float32 in [0, 1], a numpy scalar, a
/// nested dict and a list.
fn variant_request(rng: &mut Rng) -> Py {
    let mut req = libero_request(rng, 8);
    let chw: Vec<u8> = (0..3 * 8 * 8)
        .flat_map(|i| ((i % 255) as f32 / 255.0).to_le_bytes())
        .collect();
    if let Py::Dict(pairs) = &mut req {
        pairs[1].1 = Py::Nd {
            dtype: "<f4".into(),
            shape: vec![3, 8, 8],
            data: chw,
        };
        pairs.push((
            s("episode"),
            Py::Scalar {
                dtype: "<i8".into(),
                item: Box::new(Py::Int(3)),
            },
        ));
        pairs.push((
            s("extra"),
            Py::Dict(vec![
                (s("flag"), Py::Bool(false)),
                (s("gain"), Py::F64(0.5)),
                (
                    s("ids"),
                    Py::List(vec![Py::Int(-1), Py::Int(70000), Py::Nil]),
                ),
            ]),
        ));
    }
    req
}

// ---------------------------------------------------------------------------------------------
// Checks on outcomes.

/// The message of every refusal names the problem; the match is exhaustive so a new variant must
/// say what its message contains.
fn check_codec_error(e: &CodecError) {
    let msg = e.to_string();
    let has = |parts: &[&str]| {
        for p in parts {
            assert!(
                msg.contains(p),
                "{e:?} displays as {msg:?}, which lacks {p:?}"
            );
        }
    };
    match e {
        CodecError::Malformed(m) => {
            assert!(!m.is_empty());
            has(&["malformed msgpack: ", "byte"])
        }
        CodecError::TrailingBytes(n) => has(&[&n.to_string(), "trailing bytes"]),
        CodecError::NotAMap(t) => has(&["expected a msgpack map", t]),
        CodecError::UnsupportedDtype(d) => has(&["unsupported numpy dtype", &format!("{d:?}")]),
        CodecError::BigEndian(d) => has(&["big-endian", &format!("{d:?}")]),
        CodecError::InvalidArrayMap(m) => {
            assert!(!m.is_empty());
            has(&["invalid ndarray map: ", m])
        }
        CodecError::DataLength {
            expected,
            got,
            dtype,
            ..
        } => has(&[&expected.to_string(), &got.to_string(), dtype, "shape"]),
        CodecError::InvalidBool(v) => has(&["bool ndarray", &format!("{v:#04x}")]),
        CodecError::ShapeOverflow(_) => has(&["shape", "too large"]),
        CodecError::InvalidUtf8 => has(&["UTF-8"]),
        CodecError::ExtType(t) => has(&["ext type", &t.to_string()]),
        CodecError::Truncated { what, at, .. } => has(&["truncated", what, &at.to_string()]),
        CodecError::LengthExceedsFrame {
            what,
            declared,
            remaining,
            ..
        } => has(&[
            what,
            &declared.to_string(),
            &remaining.to_string(),
            "remain",
        ]),
        CodecError::TooDeep(d) => has(&["nesting", &d.to_string()]),
        CodecError::TooManyValues(n) => has(&["values", &n.to_string()]),
    }
}

fn check_request_error(e: &RequestError) {
    let msg = e.to_string();
    assert!(!msg.trim().is_empty(), "{e:?} has an empty message");
    match e {
        RequestError::Codec(c) => check_codec_error(c),
        RequestError::MissingKey { key, .. } => {
            assert!(!key.is_empty() && msg.contains(key.as_str()), "{msg}")
        }
        RequestError::Invalid { key, reason } => {
            assert!(!key.is_empty() && !reason.is_empty(), "{e:?}");
            assert!(
                msg.contains(key.as_str()) && msg.contains(reason.as_str()),
                "{msg}"
            );
        }
    }
}

struct Stats {
    cases: u64,
    accepted_by_decoder: u64,
    accepted_by_adapter: u64,
    bytes: u64,
}

/// One case through the server's path (header peek, decode, prepare); returns the decoder's result
/// for targeted assertions. The decoder runs even when the peek refuses the frame, so that every
/// frame exercises it.
fn run_case(adapter: &Adapter, frame: &[u8], st: &mut Stats) -> Result<(), CodecError> {
    st.cases += 1;
    st.bytes += frame.len() as u64;
    let peek = adapter.check_frame(frame);
    if let Err(e) = &peek {
        check_request_error(e);
    }
    let (res, peak) = measured(|| decode_map(frame));
    let bound = decode_allocation_bound(frame.len());
    assert!(
        peak <= bound,
        "decoding a {}-byte frame held {peak} bytes (bound {bound})",
        frame.len()
    );
    match res {
        Ok(dict) => {
            st.accepted_by_decoder += 1;
            if peek.is_err() {
                return Ok(());
            }
            match adapter.prepare(&dict) {
                Ok(p) => {
                    st.accepted_by_adapter += 1;
                    assert!(p.input.images.iter().any(|i| i.is_some()));
                    assert_eq!(p.state.len(), 8);
                }
                Err(e) => check_request_error(&e),
            }
            Ok(())
        }
        Err(e) => {
            check_codec_error(&e);
            Err(e)
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Mutations.

fn pick_pos(rng: &mut Rng, e: &Enc) -> usize {
    // Half the time a header: flipping pixel bytes rarely reaches new decoder code.
    if rng.chance(1, 2) && !e.markers.is_empty() {
        e.markers[rng.below(e.markers.len())]
    } else {
        rng.below(e.out.len())
    }
}

fn set_len(frame: &mut [u8], f: LenField, value: u64) {
    let bytes = value.to_be_bytes();
    frame[f.field..f.field + f.width].copy_from_slice(&bytes[8 - f.width..]);
}

/// The bytes a shape needs, computed exactly (`None`: more than u128 holds).
fn needed_bytes(shape: &[i64], itemsize: u128) -> Option<u128> {
    if shape.contains(&0) {
        return Some(0);
    }
    shape
        .iter()
        .try_fold(itemsize, |acc, &d| acc.checked_mul(u128::try_from(d).ok()?))
}

fn itemsize(dtype: &str) -> Option<usize> {
    DType::parse(dtype).ok().map(DType::itemsize)
}

/// Replaces the shape or dtype of one ndarray of the request and checks the outcome the decoder
/// must report.
fn shape_dtype_case(rng: &mut Rng, adapter: &Adapter, base: &Py, st: &mut Stats) {
    let Py::Dict(mut pairs) = base.clone() else {
        unreachable!()
    };
    let idx = rng.below(3);
    let Py::Nd { dtype, shape, data } = &mut pairs[idx].1 else {
        unreachable!()
    };
    const DTYPES: [&str; 16] = [
        "|u1",
        "<f4",
        "<f8",
        "|b1",
        "<i4",
        "<i8",
        ">f4",
        ">u1",
        "=f8",
        "f4",
        "<U4",
        "<c8",
        "<f2",
        "",
        "|V8",
        "\u{1F600}",
    ];
    if rng.chance(1, 2) {
        *dtype = DTYPES[rng.below(DTYPES.len())].into();
    } else {
        let n = rng.below(6);
        *shape = (0..n)
            .map(|_| match rng.below(6) {
                0 => 0,
                1 => -(rng.below(5) as i64) - 1,
                2 => i64::MAX - rng.below(3) as i64,
                3 => 1 << 32,
                _ => rng.below(300) as i64,
            })
            .collect();
    }
    let (dtype, shape, len) = (dtype.clone(), shape.clone(), data.len());
    let frame = encode(&Py::Dict(pairs)).out;
    let res = run_case(adapter, &frame, st);
    // What numpy-with-strict-length would say, in the decoder's order: dtype, then shape, then size.
    let err = res.err();
    match DType::parse(&dtype) {
        Err(want) => assert_eq!(err, Some(want), "dtype {dtype:?}"),
        Ok(dt) => {
            let isz = itemsize(&dtype).unwrap_or(dt.itemsize()) as u128;
            if shape.iter().any(|&d| d < 0) {
                assert!(
                    matches!(&err, Some(CodecError::InvalidArrayMap(m)) if m.contains("negative")),
                    "{shape:?}: {err:?}"
                );
            } else {
                match needed_bytes(&shape, isz) {
                    Some(n) if n <= u64::MAX as u128 && n == len as u128 => {
                        // Only a bool array can still be refused: its bytes must be 0 or 1.
                        assert!(
                            err.is_none() || matches!(err, Some(CodecError::InvalidBool(_))),
                            "{dtype} {shape:?}: {err:?}"
                        )
                    }
                    Some(n) if n <= u64::MAX as u128 => assert!(
                        matches!(err, Some(CodecError::DataLength { got, .. }) if got == len),
                        "{dtype} {shape:?}: {err:?}"
                    ),
                    _ => assert!(
                        matches!(err, Some(CodecError::ShapeOverflow(_))),
                        "{dtype} {shape:?}: {err:?}"
                    ),
                }
            }
        }
    }
}

fn campaign(cases: u64, seed: u64) -> Stats {
    let adapter = Adapter::preset("libero").expect("libero preset");
    let mut rng = Rng(seed);
    let small = libero_request(&mut rng, 16);
    let native = libero_request(&mut rng, 256);
    // What openpi's LIBERO example sends today (resized to 224 on the client).
    let resized = libero_request(&mut rng, 224);
    let variant = variant_request(&mut rng);
    let bases: Vec<(Py, Enc)> = [small, variant, native, resized]
        .into_iter()
        .map(|p| {
            let e = encode(&p);
            (p, e)
        })
        .collect();
    // The unmutated requests decode (whether the adapter takes them depends on its size policy).
    for (_, e) in &bases {
        let d = decode_map(&e.out).expect("a valid request decodes");
        assert!(matches!(d.get("observation/image"), Some(Item::Array(_))));
    }
    let mut st = Stats {
        cases: 0,
        accepted_by_decoder: 0,
        accepted_by_adapter: 0,
        bytes: 0,
    };
    while st.cases < cases {
        // Mostly the small frames: a full-size one costs ~400 KB of copying per case.
        let (py, enc) = &bases[match rng.below(20) {
            0 => 2,
            1 => 3,
            2..=7 => 1,
            _ => 0,
        }];
        let len = enc.out.len();
        match rng.below(12) {
            // (a) random bytes, short or long, sometimes behind a valid map header.
            0 => {
                let n = if rng.chance(1, 8) {
                    rng.below(4096)
                } else {
                    rng.below(64)
                };
                let mut f = rng.bytes(n);
                if rng.chance(1, 2) && !f.is_empty() {
                    f[0] = 0x80 | (rng.below(16) as u8);
                }
                let _ = run_case(&adapter, &f, &mut st);
            }
            // Bit flips.
            1 => {
                let mut f = enc.out.clone();
                for _ in 0..1 + rng.below(4) {
                    let p = pick_pos(&mut rng, enc);
                    f[p] ^= 1 << rng.below(8);
                }
                let _ = run_case(&adapter, &f, &mut st);
            }
            // Byte insertions.
            2 => {
                let mut f = enc.out.clone();
                let p = pick_pos(&mut rng, enc);
                let n = 1 + rng.below(8);
                let ins = rng.bytes(n);
                f.splice(p..p, ins);
                let _ = run_case(&adapter, &f, &mut st);
            }
            // Byte deletions.
            3 => {
                let mut f = enc.out.clone();
                let p = pick_pos(&mut rng, enc);
                let n = (1 + rng.below(8)).min(len - p);
                f.drain(p..p + n);
                let _ = run_case(&adapter, &f, &mut st);
            }
            // Truncation: the frame ends inside a value, always.
            4 => {
                let cut = if rng.chance(1, 2) {
                    pick_pos(&mut rng, enc)
                } else {
                    rng.below(len)
                };
                let err = run_case(&adapter, &enc.out[..cut], &mut st).unwrap_err();
                assert!(
                    matches!(
                        err,
                        CodecError::Truncated { .. } | CodecError::LengthExceedsFrame { .. }
                    ),
                    "cut at {cut}: {err:?}"
                );
            }
            // Length-field edits: any value; more than the frame holds must be refused at that header.
            5 | 6 => {
                let mut f = enc.out.clone();
                let lf = enc.lens[rng.below(enc.lens.len())];
                let max = if lf.width == 4 {
                    u32::MAX as u64
                } else {
                    (1u64 << (8 * lf.width)) - 1
                };
                let old = {
                    let mut b = [0u8; 8];
                    b[8 - lf.width..].copy_from_slice(&f[lf.field..lf.field + lf.width]);
                    u64::from_be_bytes(b)
                };
                let value = match rng.below(5) {
                    0 => max,
                    1 => old.saturating_sub(1),
                    2 => (old + 1).min(max),
                    3 => 0,
                    _ => rng.next() % (max + 1),
                };
                set_len(&mut f, lf, value);
                let res = run_case(&adapter, &f, &mut st);
                let after_header = lf.field + lf.width;
                let unit = if lf.kind == "map" { 2 } else { 1 };
                if value.saturating_mul(unit) > (len - after_header) as u64 {
                    assert_eq!(
                        res.unwrap_err(),
                        CodecError::LengthExceedsFrame {
                            what: lf.kind,
                            declared: value,
                            at: lf.marker,
                            remaining: len - after_header,
                        }
                    );
                }
            }
            // Shape and dtype edits.
            7 => shape_dtype_case(&mut rng, &adapter, py, &mut st),
            // Depth bombs, around the limit and far beyond it, as a value of the request.
            8 => {
                let depth = match rng.below(3) {
                    0 => MAX_DEPTH - 2 + rng.below(4),
                    1 => 1000 + rng.below(10_000),
                    _ => rng.below(MAX_DEPTH * 2),
                };
                let opener = if rng.chance(1, 2) { 0x91u8 } else { 0x81 };
                let mut f = vec![0x82, 0xa1, b'x'];
                for i in 0..depth {
                    f.push(opener);
                    if opener == 0x81 {
                        f.push((i % 100) as u8);
                    }
                }
                f.push(0xc0);
                f.extend([0xa1, b'y', 0xc2]);
                let res = run_case(&adapter, &f, &mut st);
                // The top-level map is level 1.
                if depth + 1 > MAX_DEPTH {
                    assert_eq!(
                        res.unwrap_err(),
                        CodecError::TooDeep(MAX_DEPTH),
                        "depth {depth}"
                    );
                } else {
                    assert!(res.is_ok(), "depth {depth}: {res:?}");
                }
            }
            // Huge declared lengths with small payloads, in the place of a request value.
            9 => {
                let heads: [&[u8]; 8] = [
                    &[0xc6, 0xff, 0xff, 0xff, 0xff],
                    &[0xdb, 0xff, 0xff, 0xff, 0xf0],
                    &[0xdd, 0xff, 0xff, 0xff, 0xff],
                    &[0xdf, 0x80, 0x00, 0x00, 0x00],
                    &[0xc9, 0xff, 0xff, 0xff, 0xff],
                    &[0xc5, 0xff, 0xff],
                    &[0xdc, 0xff, 0xff],
                    &[0xde, 0xff, 0xff],
                ];
                let head = heads[rng.below(heads.len())];
                let mut f = vec![0x81, 0xa1, b'k'];
                let at = f.len();
                f.extend(head);
                let tail = rng.below(32);
                f.extend(rng.bytes(tail));
                let err = run_case(&adapter, &f, &mut st).unwrap_err();
                assert!(
                    matches!(err, CodecError::LengthExceedsFrame { at: a, remaining, .. } if a == at && remaining == tail),
                    "{err:?}"
                );
            }
            // Trailing bytes after a complete request.
            10 => {
                let mut f = enc.out.clone();
                let n = 1 + rng.below(16);
                f.extend(rng.bytes(n));
                assert_eq!(
                    run_case(&adapter, &f, &mut st).unwrap_err(),
                    CodecError::TrailingBytes(n)
                );
            }
            // Splices: a chunk of the frame copied over another place.
            _ => {
                let mut f = enc.out.clone();
                let a = pick_pos(&mut rng, enc);
                let n = (1 + rng.below(64)).min(len - a);
                let chunk = f[a..a + n].to_vec();
                let p = pick_pos(&mut rng, enc);
                let end = (p + n).min(f.len());
                f.splice(p..end, chunk);
                let _ = run_case(&adapter, &f, &mut st);
            }
        }
    }
    st
}

fn env_u64(name: &str, default: u64) -> u64 {
    match std::env::var(name) {
        Ok(v) => v
            .parse()
            .unwrap_or_else(|_| panic!("{name}={v:?} is not a non-negative integer")),
        Err(_) => default,
    }
}

#[test]
fn fuzz_request_decoder() {
    let cases = env_u64("ATVLA_FUZZ_CASES", 100_000);
    let seed = env_u64("ATVLA_FUZZ_SEED", 0x00a7_7a1a_f022);
    let t = Instant::now();
    let st = campaign(cases, seed);
    let secs = t.elapsed().as_secs_f64();
    eprintln!(
        "fuzz_wire: {} cases ({:.1} MB) in {secs:.1} s = {:.0} cases/s, seed {seed:#x}; {} decoded, {} accepted by the adapter",
        st.cases,
        st.bytes as f64 / 1e6,
        st.cases as f64 / secs,
        st.accepted_by_decoder,
        st.accepted_by_adapter,
    );
    // The harness must reach both sides of the decoder, or it tests nothing.
    assert!(
        st.accepted_by_decoder > st.cases / 50,
        "too few frames decode"
    );
    assert!(st.accepted_by_decoder < st.cases, "every frame decoded");
    assert!(
        st.accepted_by_adapter > 0,
        "no frame reached the model input"
    );
}

#[test]
fn short_frame_declaring_4_gib_allocates_nothing_large() {
    // 20 bytes: {"state/xx": bin32 declaring 0xffffffff bytes} and 5 bytes of payload.
    let mut frame20 = vec![0x81, 0xa8];
    frame20.extend(b"state/xx");
    frame20.extend([0xc6, 0xff, 0xff, 0xff, 0xff]);
    frame20.extend([7u8; 5]);
    assert_eq!(frame20.len(), 20);
    let (res, peak) = measured(|| decode(&frame20));
    let err = res.unwrap_err();
    assert_eq!(
        err,
        CodecError::LengthExceedsFrame {
            what: "bin",
            declared: u32::MAX as u64,
            at: 10,
            remaining: 5,
        }
    );
    assert!(peak < 4096, "refusing it allocated {peak} bytes");
    // The same announcement as an ndarray whose shape needs 4 GiB: refused by the size check,
    // before any element storage exists.
    let nd = encode(&Py::Nd {
        dtype: "<f4".into(),
        shape: vec![1 << 15, 1 << 15],
        data: vec![],
    })
    .out;
    let (res, peak) = measured(|| decode(&nd));
    assert!(
        matches!(
            res,
            Err(CodecError::DataLength {
                expected: 4_294_967_296,
                got: 0,
                ..
            })
        ),
        "{res:?}"
    );
    assert!(peak < 4096, "refusing it allocated {peak} bytes");
}

#[test]
fn value_count_bound_holds_for_the_worst_frame() {
    // The densest frame for the tree: one-byte values (nil) in an array.
    let n = 200_000usize;
    let mut f = vec![0xdd];
    f.extend((n as u32).to_be_bytes());
    f.extend(std::iter::repeat_n(0xc0, n));
    let (res, peak) = measured(|| decode(&f));
    assert!(matches!(res, Ok(Item::List(ref v)) if v.len() == n));
    assert!(peak <= decode_allocation_bound(f.len()), "{peak}");
}
