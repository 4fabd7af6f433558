//! Safe wrappers over the few oneMKL CBLAS routines the linear layers use: the bf16 GEMM with f32
//! accumulation and output (`cblas_gemm_bf16bf16f32`, its `_pack`/`_compute` pair), and `sgemm`.
//! All FFI of the crate lives here; `build.rs` links MKL statically and sets `cfg(atvla_mkl)`.
//!
//! Threads: the *sequential* MKL is linked and each call is split over column blocks of the
//! output, one rayon task per block. A threaded MKL (OpenMP) next to candle's rayon pool makes
//! both pools spin on the same cores: alternating an MKL GEMM with a rayon loop measured 1.8×
//! the sum of the two alone on π0's expert shape; `OMP_WAIT_POLICY=PASSIVE` would fix that only
//! if set before libgomp initialises (before `main`). One pool is simpler and costs ≈10 % on
//! the smallest shapes. The weight of a packed layer is packed per column block, once.
//!
//! Shapes are row-major: `C[m, n] = A[m, k] · op(B)`, with `B` stored `[n, k]` (`op = ᵀ`, a
//! PyTorch `Linear` weight) or `[k, n]` (`op = identity`).

use rayon::prelude::*;

/// How `B` is stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BLayout {
    /// `[n, k]`: `C = A·Bᵀ` (a linear layer's forward).
    Nk,
    /// `[k, n]`: `C = A·B` (the input gradient `dX = dY·W` through a `[n, k]` weight).
    Kn,
}

/// Column blocks `[n0, n1)` for `tasks` tasks: multiples of 64 columns (MKL's AMX kernels work
/// on 16- and 64-wide panels), none empty, covering `0..n`.
pub fn column_blocks(n: usize, tasks: usize) -> Vec<(usize, usize)> {
    const ALIGN: usize = 64;
    let tasks = tasks.max(1).min(n.div_ceil(ALIGN).max(1));
    let per = n.div_ceil(tasks).div_ceil(ALIGN) * ALIGN;
    let mut out = Vec::with_capacity(tasks);
    let mut n0 = 0;
    while n0 < n {
        let n1 = (n0 + per).min(n);
        out.push((n0, n1));
        n0 = n1;
    }
    out
}

/// Widest column block of an f32 product. Two 16384-column blocks of Gemma-2B's stacked
/// gate/up (n = 32768, m = 308) ran sgemm at 120 GFLOP/s on 2 cores; 1024-column blocks (32
/// tasks) at 157, and no other π0 shape changed (`examples/gemm.rs`, AMD EPYC with AVX2 only).
/// MKL-widened bf16 uses the same blocks ([`Split::Narrow`]); the native AMX / AVX512-BF16
/// kernels keep one block per thread, as they were measured (no AMX machine was at hand to
/// measure another split).
const F32_MAX_BLOCK: usize = 1024;

/// Column blocks of an f32 product of width `n`: a multiple of the thread count, each at most
/// [`F32_MAX_BLOCK`] wide where `n` allows.
fn sgemm_blocks(n: usize) -> Vec<(usize, usize)> {
    let t = rayon::current_num_threads().max(1);
    column_blocks(n, t * n.div_ceil(t * F32_MAX_BLOCK))
}

/// How a bf16 product is split over the rayon tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    /// One column block per thread: what MKL's native AMX / AVX512-BF16 kernels were measured
    /// with.
    PerThread,
    /// As f32 products (`sgemm_blocks`): where MKL widens bf16 to f32 itself (no AMX or
    /// AVX512-BF16) it behaves as sgemm does, gate/up 114 → 150 GFLOP/s (`examples/gemm.rs`).
    Narrow,
}

impl Split {
    fn blocks(self, n: usize) -> Vec<(usize, usize)> {
        match self {
            Split::PerThread => column_blocks(n, rayon::current_num_threads()),
            Split::Narrow => sgemm_blocks(n),
        }
    }
}

/// A raw output pointer handed to the column-block tasks: each writes a disjoint set of
/// columns of `C`.
#[derive(Clone, Copy)]
#[cfg_attr(not(atvla_mkl), allow(dead_code))]
struct OutPtr(*mut f32);
// SAFETY: the tasks write disjoint columns (see `column_blocks`), and the pointer outlives them
// (the caller's `&mut` borrow spans the parallel loop).
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

/// Whether MKL was linked at build time.
pub const LINKED: bool = cfg!(atvla_mkl);

#[cfg(atvla_mkl)]
mod ffi {
    //! Declarations from `mkl_cblas.h` / `mkl_service.h` (oneMKL 2026.2, LP64: `MKL_INT` is
    //! `i32`). bf16 is passed as its `u16` bits (`MKL_BF16` is `unsigned short`).
    pub const ROW_MAJOR: i32 = 101;
    pub const NO_TRANS: i32 = 111;
    pub const TRANS: i32 = 112;
    pub const PACKED: i32 = 151;
    pub const B_MATRIX: i32 = 162;

    extern "C" {
        pub fn cblas_sgemm(
            layout: i32,
            ta: i32,
            tb: i32,
            m: i32,
            n: i32,
            k: i32,
            alpha: f32,
            a: *const f32,
            lda: i32,
            b: *const f32,
            ldb: i32,
            beta: f32,
            c: *mut f32,
            ldc: i32,
        );
        pub fn cblas_gemm_bf16bf16f32(
            layout: i32,
            ta: i32,
            tb: i32,
            m: i32,
            n: i32,
            k: i32,
            alpha: f32,
            a: *const u16,
            lda: i32,
            b: *const u16,
            ldb: i32,
            beta: f32,
            c: *mut f32,
            ldc: i32,
        );
        pub fn cblas_gemm_bf16bf16f32_pack_get_size(id: i32, m: i32, n: i32, k: i32) -> usize;
        pub fn cblas_gemm_bf16bf16f32_pack(
            layout: i32,
            id: i32,
            trans: i32,
            m: i32,
            n: i32,
            k: i32,
            src: *const u16,
            ld: i32,
            dest: *mut u16,
        );
        pub fn cblas_gemm_bf16bf16f32_compute(
            layout: i32,
            ta: i32,
            tb: i32,
            m: i32,
            n: i32,
            k: i32,
            alpha: f32,
            a: *const u16,
            lda: i32,
            b: *const u16,
            ldb: i32,
            beta: f32,
            c: *mut f32,
            ldc: i32,
        );
        // `mkl_get_version_string` is a macro for this name; the lower-case symbol is the
        // Fortran entry point (pointer arguments).
        #[link_name = "MKL_Get_Version_String"]
        pub fn mkl_get_version_string(buf: *mut std::ffi::c_char, len: i32);
    }
}

/// MKL's version line, e.g. "Intel(R) oneAPI Math Kernel Library Version 2026.2 …".
pub fn version() -> Option<String> {
    #[cfg(atvla_mkl)]
    {
        let mut buf = vec![0 as std::ffi::c_char; 256];
        // SAFETY: MKL writes at most `len` bytes, NUL-terminated, into `buf`.
        unsafe { ffi::mkl_get_version_string(buf.as_mut_ptr(), buf.len() as i32) };
        let bytes: Vec<u8> = buf
            .iter()
            .take_while(|&&c| c != 0)
            .map(|&c| c as u8)
            .collect();
        Some(String::from_utf8_lossy(&bytes).trim().to_string())
    }
    #[cfg(not(atvla_mkl))]
    None
}

/// Why an MKL call cannot run.
#[derive(Debug, thiserror::Error)]
pub enum MklError {
    #[error("MKL was not linked at build time")]
    NotLinked,
    #[error("gemm {what}: dimension {dim} exceeds MKL's 32-bit integers")]
    TooLarge { what: &'static str, dim: usize },
    #[error("gemm {what}: buffer of {got} elements, expected {want}")]
    Size {
        what: &'static str,
        got: usize,
        want: usize,
    },
}

fn i32_dim(what: &'static str, d: usize) -> Result<i32, MklError> {
    i32::try_from(d).map_err(|_| MklError::TooLarge { what, dim: d })
}

fn check_len(what: &'static str, got: usize, want: usize) -> Result<(), MklError> {
    if got == want {
        Ok(())
    } else {
        Err(MklError::Size { what, got, want })
    }
}

/// Checks `A[m,k]`, `B` (`n·k` elements), `C[m,n]`, and that every dimension and product used as
/// a leading dimension fits MKL's `i32`.
fn check_shapes(
    what: &'static str,
    (m, n, k): (usize, usize, usize),
    (a, b, c): (usize, usize, usize),
) -> Result<(), MklError> {
    for d in [m, n, k] {
        i32_dim(what, d)?;
    }
    check_len(what, a, m * k)?;
    check_len(what, b, n * k)?;
    check_len(what, c, m * n)
}

/// `C[m, n] = A[m, k] · op(B)` in f32 (`cblas_sgemm`), split over rayon tasks by column block.
pub fn sgemm(
    a: &[f32],
    b: &[f32],
    layout: BLayout,
    (m, n, k): (usize, usize, usize),
    c: &mut [f32],
) -> Result<(), MklError> {
    check_shapes("sgemm", (m, n, k), (a.len(), b.len(), c.len()))?;
    if !LINKED {
        return Err(MklError::NotLinked);
    }
    if k == 0 {
        c.fill(0.0);
        return Ok(());
    }
    // The dense case of the strided product: A with ld = k, B `[n, k]` transposed or `[k, n]`.
    let a = Strided {
        data: a,
        ld: k,
        trans: false,
    };
    let b = match layout {
        BLayout::Nk => Strided {
            data: b,
            ld: k,
            trans: true,
        },
        BLayout::Kn => Strided {
            data: b,
            ld: n,
            trans: false,
        },
    };
    sgemm_strided((m, n, k), a, b, 0.0, c, n)
}

/// One f32 operand of [`sgemm_strided`]: a row-major matrix inside `data` with leading
/// dimension `ld`, read as stored (`trans = false`) or transposed.
#[derive(Clone, Copy)]
pub struct Strided<'a> {
    pub data: &'a [f32],
    pub ld: usize,
    pub trans: bool,
}

impl Strided<'_> {
    /// Elements this operand spans when it serves as a `rows × cols` operand.
    fn span(&self, rows: usize, cols: usize) -> usize {
        let (r, c) = if self.trans {
            (cols, rows)
        } else {
            (rows, cols)
        };
        if r == 0 || c == 0 {
            0
        } else {
            (r - 1) * self.ld + c
        }
    }
}

/// `C[m, n] = op(A)·op(B) + beta·C` in f32 on strided operands (`C` with leading dimension
/// `ldc`): attention's products read and write blocks of larger buffers in place. Split over
/// rayon tasks by column block, as [`sgemm`].
pub fn sgemm_strided(
    (m, n, k): (usize, usize, usize),
    a: Strided<'_>,
    b: Strided<'_>,
    beta: f32,
    c: &mut [f32],
    ldc: usize,
) -> Result<(), MklError> {
    check_strided((m, n, k), &a, &b, c.len(), ldc)?;
    if !LINKED {
        return Err(MklError::NotLinked);
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    let out = OutPtr(c.as_mut_ptr());
    sgemm_blocks(n).into_par_iter().for_each(|(n0, n1)| {
        let _ = (&a, &b, out, n0, n1, beta, ldc);
        #[cfg(atvla_mkl)]
        {
            let t = |tr: bool| if tr { ffi::TRANS } else { ffi::NO_TRANS };
            // Columns n0..n1 of op(B): rows n0.. of a transposed B, columns n0.. of a plain one.
            let boff = if b.trans { n0 * b.ld } else { n0 };
            // SAFETY: every dimension fits i32 and each operand's span was checked above; this
            // task writes columns n0..n1 of C only.
            unsafe {
                ffi::cblas_sgemm(
                    ffi::ROW_MAJOR,
                    t(a.trans),
                    t(b.trans),
                    m as i32,
                    (n1 - n0) as i32,
                    k as i32,
                    1.0,
                    a.data.as_ptr(),
                    a.ld as i32,
                    b.data.as_ptr().add(boff),
                    b.ld as i32,
                    beta,
                    out.0.add(n0),
                    ldc as i32,
                )
            }
        }
    });
    Ok(())
}

/// That every dimension fits MKL's `i32` and each operand of a strided product spans no more
/// than its buffer (the bounds every route of such a product relies on).
pub fn check_strided(
    (m, n, k): (usize, usize, usize),
    a: &Strided<'_>,
    b: &Strided<'_>,
    c_len: usize,
    ldc: usize,
) -> Result<(), MklError> {
    for d in [m, n, k, a.ld, b.ld, ldc] {
        i32_dim("sgemm strided", d)?;
    }
    check_span("sgemm strided A", a.data.len(), a.span(m, k))?;
    check_span("sgemm strided B", b.data.len(), b.span(k, n))?;
    let c_span = if m == 0 || n == 0 {
        0
    } else {
        (m - 1) * ldc + n
    };
    check_span("sgemm strided C", c_len, c_span)
}

fn check_span(what: &'static str, got: usize, want: usize) -> Result<(), MklError> {
    if got >= want {
        Ok(())
    } else {
        Err(MklError::Size { what, got, want })
    }
}

/// `C[m, n] = A[m, k] · op(B)` with bf16 inputs, f32 accumulation and output
/// (`cblas_gemm_bf16bf16f32`), split over rayon tasks by column block.
pub fn gemm_bf16(
    a: &[u16],
    b: &[u16],
    layout: BLayout,
    (m, n, k): (usize, usize, usize),
    c: &mut [f32],
    split: Split,
) -> Result<(), MklError> {
    check_shapes("bf16", (m, n, k), (a.len(), b.len(), c.len()))?;
    if !LINKED {
        return Err(MklError::NotLinked);
    }
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        c.fill(0.0);
        return Ok(());
    }
    let out = OutPtr(c.as_mut_ptr());
    split.blocks(n).into_par_iter().for_each(|(n0, n1)| {
        let _ = (&a, &b, out, n0, n1, layout);
        #[cfg(atvla_mkl)]
        {
            let (tb, boff, ldb) = match layout {
                BLayout::Nk => (ffi::TRANS, n0 * k, k),
                BLayout::Kn => (ffi::NO_TRANS, n0, n),
            };
            // SAFETY: as in `sgemm`.
            unsafe {
                ffi::cblas_gemm_bf16bf16f32(
                    ffi::ROW_MAJOR,
                    ffi::NO_TRANS,
                    tb,
                    m as i32,
                    (n1 - n0) as i32,
                    k as i32,
                    1.0,
                    a.as_ptr(),
                    k as i32,
                    b.as_ptr().add(boff),
                    ldb as i32,
                    0.0,
                    out.0.add(n0),
                    n as i32,
                )
            }
        }
    });
    Ok(())
}

/// A 64-byte line: MKL wants its packed buffers 64-byte aligned.
#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Line([u8; 64]);

/// One column block of a packed weight, in MKL's opaque packed format.
struct PackedBlock {
    n0: usize,
    n1: usize,
    buf: Vec<Line>,
}

/// A `[n, k]` bf16 weight in MKL's packed format (`cblas_gemm_bf16bf16f32_pack` of `Bᵀ`), one
/// block per rayon task, made once at load. About the weight's own size.
pub struct PackedBf16 {
    n: usize,
    k: usize,
    blocks: Vec<PackedBlock>,
}

impl std::fmt::Debug for PackedBf16 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PackedBf16")
            .field("n", &self.n)
            .field("k", &self.k)
            .field("blocks", &self.blocks.len())
            .finish()
    }
}

/// Rows the pack is sized for. MKL's packed `B` does not depend on `M` in practice (a pack made
/// for M = 304 gave bit-identical rows at M = 153); `packed_equals_plain_at_any_m` checks this
/// build against the unpacked call at several `m`.
const PACK_M: usize = 256;

impl PackedBf16 {
    /// Packs `w: [n, k]` (bf16 bits, row-major), in column blocks as `split` says.
    pub fn new(w: &[u16], n: usize, k: usize, split: Split) -> Result<Self, MklError> {
        check_shapes(
            "bf16 pack",
            (PACK_M, n, k),
            (PACK_M * k, w.len(), PACK_M * n),
        )?;
        if !LINKED {
            return Err(MklError::NotLinked);
        }
        let blocks = split
            .blocks(n)
            .into_par_iter()
            .map(|(n0, n1)| {
                let _ = (&w, k);
                #[cfg(atvla_mkl)]
                {
                    let nb = (n1 - n0) as i32;
                    // SAFETY: plain size query.
                    let bytes = unsafe {
                        ffi::cblas_gemm_bf16bf16f32_pack_get_size(
                            ffi::B_MATRIX,
                            PACK_M as i32,
                            nb,
                            k as i32,
                        )
                    };
                    let mut buf = vec![Line([0; 64]); bytes.div_ceil(64)];
                    // SAFETY: `buf` holds at least `bytes` bytes, 64-byte aligned; the source
                    // block is rows n0..n1 of `w` (ld = k), in bounds.
                    unsafe {
                        ffi::cblas_gemm_bf16bf16f32_pack(
                            ffi::ROW_MAJOR,
                            ffi::B_MATRIX,
                            ffi::TRANS,
                            PACK_M as i32,
                            nb,
                            k as i32,
                            w.as_ptr().add(n0 * k),
                            k as i32,
                            buf.as_mut_ptr().cast::<u16>(),
                        )
                    };
                    PackedBlock { n0, n1, buf }
                }
                #[cfg(not(atvla_mkl))]
                PackedBlock {
                    n0,
                    n1,
                    buf: Vec::new(),
                }
            })
            .collect();
        Ok(Self { n, k, blocks })
    }

    pub fn out_dim(&self) -> usize {
        self.n
    }

    pub fn in_dim(&self) -> usize {
        self.k
    }

    /// Bytes held by the packed blocks.
    pub fn bytes(&self) -> usize {
        self.blocks.iter().map(|b| b.buf.len() * 64).sum()
    }

    /// `C[m, n] = A[m, k] · Wᵀ` (`cblas_gemm_bf16bf16f32_compute`), one task per packed block.
    pub fn matmul(&self, a: &[u16], m: usize, c: &mut [f32]) -> Result<(), MklError> {
        let (n, k) = (self.n, self.k);
        check_shapes("bf16 packed", (m, n, k), (a.len(), n * k, c.len()))?;
        if m == 0 || n == 0 {
            return Ok(());
        }
        let out = OutPtr(c.as_mut_ptr());
        self.blocks.par_iter().for_each(|blk| {
            let _ = (&a, out, blk.n0, blk.n1, &blk.buf);
            #[cfg(atvla_mkl)]
            // SAFETY: shapes checked; the block's packed buffer was made for (n1 − n0, k); this
            // task writes columns n0..n1 of C (ldc = n). `ldb` is ignored for a packed B.
            unsafe {
                ffi::cblas_gemm_bf16bf16f32_compute(
                    ffi::ROW_MAJOR,
                    ffi::NO_TRANS,
                    ffi::PACKED,
                    m as i32,
                    (blk.n1 - blk.n0) as i32,
                    k as i32,
                    1.0,
                    a.as_ptr(),
                    k as i32,
                    blk.buf.as_ptr().cast::<u16>(),
                    k as i32,
                    0.0,
                    out.0.add(blk.n0),
                    n as i32,
                )
            }
        });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn column_blocks_cover_without_gaps() {
        for (n, t) in [
            (1, 2),
            (64, 2),
            (65, 2),
            (4096, 2),
            (4097, 3),
            (100, 8),
            (0, 2),
        ] {
            let b = column_blocks(n, t);
            let mut at = 0;
            for &(n0, n1) in &b {
                assert_eq!(n0, at);
                assert!(n1 > n0);
                assert!(n1 == n || (n1 - n0) % 64 == 0, "{n} {t}: {b:?}");
                at = n1;
            }
            assert_eq!(at, n);
            assert!(b.len() <= t.max(1));
        }
    }

    /// f32 products split into ≤ 1024-column blocks, a multiple of the threads, covering `n`.
    #[test]
    fn sgemm_blocks_are_narrow() {
        let t = rayon::current_num_threads();
        for n in [1, 64, 2048, 2560, 8192, 32768] {
            let b = sgemm_blocks(n);
            assert_eq!(b.first().map(|x| x.0), Some(0));
            assert_eq!(b.last().map(|x| x.1), Some(n));
            if n >= t * F32_MAX_BLOCK {
                assert_eq!(b.len() % t, 0, "{n}");
                assert!(b.iter().all(|&(a, z)| z - a <= F32_MAX_BLOCK), "{n}: {b:?}");
            }
        }
    }

    fn bf16_bits(v: &[f32]) -> Vec<u16> {
        v.iter()
            .map(|&x| half::bf16::from_f32(x).to_bits())
            .collect()
    }

    fn det(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| (((i as u32).wrapping_mul(2654435761) ^ seed) % 1000) as f32 / 500.0 - 1.0)
            .collect()
    }

    /// Exact f64 reference of `A·op(B)` on the bf16-rounded inputs.
    fn reference(a: &[u16], b: &[u16], layout: BLayout, m: usize, n: usize, k: usize) -> Vec<f64> {
        let f = |x: u16| half::bf16::from_bits(x).to_f64();
        let mut c = vec![0f64; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k)
                    .map(|p| {
                        let bv = match layout {
                            BLayout::Nk => b[j * k + p],
                            BLayout::Kn => b[p * n + j],
                        };
                        f(a[i * k + p]) * f(bv)
                    })
                    .sum();
            }
        }
        c
    }

    fn max_err(c: &[f32], r: &[f64]) -> f64 {
        c.iter()
            .zip(r)
            .map(|(&x, &y)| (x as f64 - y).abs())
            .fold(0.0, f64::max)
    }

    /// Both layouts, both routines, against an f64 reference on the same bf16 inputs: with f32
    /// accumulation the error is that of an f32 sum of `k` products of size ≤ 1 (≤ k·2⁻²⁴·k).
    #[test]
    fn gemms_match_f64_reference() {
        if !LINKED {
            assert!(matches!(
                gemm_bf16(
                    &[0],
                    &[0],
                    BLayout::Nk,
                    (1, 1, 1),
                    &mut [0.0],
                    Split::PerThread
                ),
                Err(MklError::NotLinked)
            ));
            return;
        }
        // n wide enough for several narrow blocks.
        let (m, n, k) = (7, 2200, 45);
        let a = bf16_bits(&det(m * k, 1));
        let b = bf16_bits(&det(n * k, 2));
        for layout in [BLayout::Nk, BLayout::Kn] {
            let r = reference(&a, &b, layout, m, n, k);
            for split in [Split::PerThread, Split::Narrow] {
                let mut c = vec![f32::NAN; m * n];
                gemm_bf16(&a, &b, layout, (m, n, k), &mut c, split).unwrap();
                assert!(max_err(&c, &r) < 1e-4, "bf16 {layout:?} {split:?}");
            }
            let af: Vec<f32> = a
                .iter()
                .map(|&x| half::bf16::from_bits(x).to_f32())
                .collect();
            let bf: Vec<f32> = b
                .iter()
                .map(|&x| half::bf16::from_bits(x).to_f32())
                .collect();
            let mut c = vec![f32::NAN; m * n];
            sgemm(&af, &bf, layout, (m, n, k), &mut c).unwrap();
            assert!(max_err(&c, &r) < 1e-4, "sgemm {layout:?}");
        }
    }

    /// A weight packed once serves every `m`: every `m` matches the f64 reference. (Not bit
    /// for bit across `m`: MKL picks its kernel and K-blocking by `m` and by the threads it has
    /// free, so the summation order, hence the last bit, may differ; a CI run saw m = 1 differ
    /// in the last ulp.)
    #[test]
    fn packed_serves_any_m() {
        if !LINKED {
            assert!(PackedBf16::new(&[0], 1, 1, Split::PerThread).is_err());
            return;
        }
        let (n, k, mmax) = (300, 96, 817);
        let w = bf16_bits(&det(n * k, 3));
        let p = PackedBf16::new(&w, n, k, Split::PerThread).unwrap();
        assert!(p.bytes() >= n * k * 2);
        let a = bf16_bits(&det(mmax * k, 4));
        let mut full = vec![f32::NAN; mmax * n];
        p.matmul(&a, mmax, &mut full).unwrap();
        let r = reference(&a, &w, BLayout::Nk, mmax, n, k);
        assert!(max_err(&full, &r) < 1e-4);
        for m in [1, 51, 204, 304] {
            let mut c = vec![f32::NAN; m * n];
            p.matmul(&a[..m * k], m, &mut c).unwrap();
            assert!(max_err(&c, &r[..m * n]) < 1e-4, "m = {m}");
        }
        // Narrow blocks: a width that splits into several.
        let n = 2200;
        let w = bf16_bits(&det(n * k, 5));
        let p = PackedBf16::new(&w, n, k, Split::Narrow).unwrap();
        assert!(p.blocks.len() > 2);
        let r = reference(&a[..204 * k], &w, BLayout::Nk, 204, n, k);
        for m in [1, 51, 204] {
            let mut c = vec![f32::NAN; m * n];
            p.matmul(&a[..m * k], m, &mut c).unwrap();
            assert!(max_err(&c, &r[..m * n]) < 1e-4, "narrow, m = {m}");
        }
    }

    #[test]
    fn wrong_sizes_are_errors() {
        let mut c = vec![0f32; 4];
        let e = sgemm(&[0.0; 3], &[0.0; 4], BLayout::Nk, (2, 2, 2), &mut c).unwrap_err();
        assert!(e.to_string().contains("3 elements, expected 4"), "{e}");
    }
}
