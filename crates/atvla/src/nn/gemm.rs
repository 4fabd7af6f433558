//! The CPU GEMM of every linear layer, `y = x·Wᵀ`, and which library runs it.
//!
//! - bf16 weights (π0's checkpoints): `x` stays f32, is rounded to bf16 as the GEMM's input, and
//!   the product is accumulated and returned in f32 — oneMKL's `cblas_gemm_bf16bf16f32`: on
//!   AMX-BF16 or AVX512-BF16 natively, with the weight packed once at load ([`Linear::pack`](crate::nn::Linear::pack));
//!   on other x86-64 CPUs unpacked, MKL widening the bf16 panels to f32 itself at about
//!   sgemm's speed, with the weights still held in bf16. candle's CPU matmul has no bf16 kernel (it
//!   widens both operands to f32 and rounds the product back to bf16), up to ≈10× slower on
//!   π0's shapes; without MKL that is the fallback.
//! - f32 weights: MKL's `sgemm`, else OpenBLAS when present ([`super::blas`]), else candle.
//!
//! Activations, norms, softmax and the residual stream therefore run in f32 on the CPU whatever
//! the weights' dtype ([`activation_dtype`]); candle's bf16 elementwise ops are several times
//! slower than its f32 ones. Other devices keep the weights' dtype throughout.
//!
//! The op has a backward pass: `dX = dY·W` through the same library (the f32 `dY` rounded to
//! bf16 for a bf16 `W`), `dW = dYᵀ·X` by [`at_b`] (f32: MKL reading `dY` transposed); each only for an operand that leads
//! back to a `Var`. A frozen operand (a plain `Tensor`: `Tensor::track_op` is false) gets no
//! gradient and costs no backward GEMM, unlike candle's own `Matmul` backward (`backprop.rs`),
//! which computes and stores both operands' gradients.
//!
//! `ATVLA_GEMM=candle` forces candle's kernels (comparisons, debugging).

use std::sync::{Arc, OnceLock};

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CustomOp2, DType, Device, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::blas;
use super::mkl::{self, BLayout, PackedBf16, Split};

/// What the CPU GEMMs run on in this process.
#[derive(Debug, Clone)]
pub struct GemmPath {
    /// bf16 weights go through MKL's bf16 GEMM.
    pub mkl_bf16: bool,
    /// That GEMM runs natively (AMX-BF16 or AVX512-BF16). Only then are bf16 weights packed
    /// at load: where MKL widens bf16 to f32, its pack holds f32 panels (3.6× the bf16 bytes of
    /// a 2048 × 1024 matrix), while the unpacked call runs at 90–100 % of the packed one's
    /// speed (`examples/gemm.rs`, AMD EPYC).
    pub bf16_native: bool,
    /// f32 weights go through MKL's sgemm.
    pub mkl_f32: bool,
    /// One line for logs and benchmarks, e.g. "bf16: MKL AMX bf16 (packed); f32: MKL sgemm".
    pub description: String,
}

impl GemmPath {
    /// How a bf16 product splits over the threads: as measured for its kernel.
    pub fn bf16_split(&self) -> Split {
        if self.bf16_native {
            Split::PerThread
        } else {
            Split::Narrow
        }
    }
}

/// Whether this CPU has AMX-BF16 (Linux's `/proc/cpuinfo` flag: the `amx-tile` feature test is
/// unstable in Rust, and MKL itself asks the kernel for the tile permission).
fn cpu_has_amx_bf16() -> bool {
    std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|s| {
        s.lines()
            .find(|l| l.starts_with("flags"))
            .is_some_and(|l| l.split_whitespace().any(|f| f == "amx_bf16"))
    })
}

fn cpu_has_avx512_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

fn detect() -> GemmPath {
    let forced = std::env::var("ATVLA_GEMM").is_ok_and(|v| v == "candle");
    let f32_other = || match blas::backend() {
        Some(name) => format!("OpenBLAS sgemm ({name})"),
        None => "candle matmul".to_string(),
    };
    if forced || !mkl::LINKED {
        let why = if forced {
            "ATVLA_GEMM=candle"
        } else {
            "no MKL at build time"
        };
        return GemmPath {
            mkl_bf16: false,
            bf16_native: false,
            mkl_f32: false,
            description: format!("bf16: candle fallback ({why}); f32: {}", f32_other()),
        };
    }
    let version = mkl::version().unwrap_or_default();
    let (amx, avx) = (cpu_has_amx_bf16(), cpu_has_avx512_bf16());
    let bf16 = if amx {
        "MKL AMX bf16 (packed)"
    } else if avx {
        "MKL AVX512-BF16 (packed)"
    } else {
        // MKL's bf16 GEMM runs on any x86-64: it widens the panels to f32 as it copies them,
        // at 78–97 % of sgemm's speed on π0's shapes (AMD EPYC, AVX2; `examples/gemm.rs`),
        // where candle's fallback reached 17–78 %.
        "MKL bf16 (no AMX/AVX512-BF16: widened to f32 inside MKL, weights kept in bf16)"
    };
    GemmPath {
        mkl_bf16: true,
        bf16_native: amx || avx,
        mkl_f32: true,
        description: format!("bf16: {bf16}; f32: MKL sgemm [{version}]"),
    }
}

/// The GEMM path of this process, detected once; the first call logs it.
pub fn path() -> &'static GemmPath {
    static PATH: OnceLock<GemmPath> = OnceLock::new();
    PATH.get_or_init(|| {
        let p = detect();
        tracing::info!("gemm: {}", p.description);
        p
    })
}

/// The dtype activations run in for weights of `weights` on `device`: f32 on the CPU for half
/// precision weights (see the module doc), else the weights' own.
pub fn activation_dtype(weights: DType, device: &Device) -> DType {
    match weights {
        DType::BF16 | DType::F16 if device.is_cpu() => DType::F32,
        d => d,
    }
}

/// The dtype a linear layer with weight `w` takes its input in.
pub fn input_dtype(w: &Tensor) -> DType {
    activation_dtype(w.dtype(), w.device())
}

/// f32 → bf16 bits, round to nearest even (NaN stays NaN), branch-free so it vectorises, over
/// the thread pool (the cast of a GEMM input is on the critical path).
pub fn to_bf16_bits(x: &[f32]) -> Vec<u16> {
    #[inline(always)]
    fn one(v: f32) -> u16 {
        let b = v.to_bits();
        let rounded = (b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16) as u16;
        let quiet_nan = ((b >> 16) as u16) | 0x40;
        if v.is_nan() {
            quiet_nan
        } else {
            rounded
        }
    }
    let mut out = vec![0u16; x.len()];
    out.par_chunks_mut(16384)
        .zip(x.par_chunks(16384))
        .for_each(|(o, s)| {
            for (d, &v) in o.iter_mut().zip(s) {
                *d = one(v);
            }
        });
    out
}

fn bf16_bits(v: &[half::bf16]) -> &[u16] {
    // SAFETY: `half::bf16` is `#[repr(transparent)]` over `u16`.
    unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<u16>(), v.len()) }
}

fn from_f32_to_bf16(v: &[f32]) -> Vec<half::bf16> {
    v.par_iter().map(|&x| half::bf16::from_f32(x)).collect()
}

/// Packs a frozen bf16 weight `[n, k]` for [`PackedBf16::matmul`], when that path runs: on the
/// CPU, MKL's native bf16 GEMM available ([`GemmPath::bf16_native`]), and `w` not a `Var` (an
/// optimiser would update it in place, leaving the pack stale). Otherwise `None`.
pub fn pack(w: &Tensor) -> Result<Option<Arc<PackedBf16>>> {
    if !super::paths::fast_cpu(w.device())
        || w.dtype() != DType::BF16
        || w.rank() != 2
        || w.track_op()
    {
        return Ok(None);
    }
    if !path().bf16_native {
        return Ok(None);
    }
    let (n, k) = w.dims2()?;
    let w = w.contiguous()?;
    let (storage, layout) = w.storage_and_layout();
    let candle_core::Storage::Cpu(CpuStorage::BF16(v)) = &*storage else {
        return Ok(None);
    };
    let (s, e) = layout
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg("gemm pack: weight not contiguous".into()))?;
    let p = PackedBf16::new(bf16_bits(&v[s..e]), n, k, path().bf16_split()).map_err(mkl_err)?;
    Ok(Some(Arc::new(p)))
}

fn mkl_err(e: mkl::MklError) -> candle_core::Error {
    candle_core::Error::Msg(e.to_string())
}

fn contiguous_slice<'a, T>(v: &'a [T], l: &Layout, what: &str) -> Result<&'a [T]> {
    let (s, e) = l
        .contiguous_offsets()
        .ok_or_else(|| candle_core::Error::Msg(format!("gemm: {what} not contiguous")))?;
    Ok(&v[s..e])
}

/// The values of two contiguous f32 CPU operands (`what` names the op in the error).
fn f32_operands<'a>(
    (sa, al): (&'a CpuStorage, &Layout),
    (sb, bl): (&'a CpuStorage, &Layout),
    what: &str,
) -> Result<(&'a [f32], &'a [f32])> {
    let (CpuStorage::F32(a), CpuStorage::F32(b)) = (sa, sb) else {
        return Err(candle_core::Error::Msg(format!("{what}: f32 expected")));
    };
    Ok((
        contiguous_slice(a, al, "lhs")?,
        contiguous_slice(b, bl, "rhs")?,
    ))
}

/// candle's own kernel for `C = A·op(B)` on one dtype (the fallback).
fn candle_matmul(
    a: &CpuStorage,
    al: &Layout,
    b: &CpuStorage,
    bl: &Layout,
    layout: BLayout,
    (m, n, k): (usize, usize, usize),
) -> Result<CpuStorage> {
    match layout {
        BLayout::Nk => a.matmul(b, (1, m, n, k), al, &bl.transpose(0, 1)?),
        BLayout::Kn => a.matmul(b, (1, m, n, k), al, bl),
    }
}

/// `C = A·op(B)` for the CPU storages of a 2-D `A: [m, k]` and `B` (`[n, k]` or `[k, n]`),
/// through the path of [`path`]. f32 `A` with bf16 `B` gives f32.
fn cpu_gemm(
    a: (&CpuStorage, &Layout),
    b: (&CpuStorage, &Layout),
    layout: BLayout,
    mnk: (usize, usize, usize),
    packed: Option<&PackedBf16>,
) -> Result<CpuStorage> {
    let (m, n, k) = mnk;
    let ((sa, al), (sb, bl)) = (a, b);
    let p = path();
    // MKL writes every output (beta = 0); zeroed pages come from the OS for large buffers.
    let zeros = || vec![0f32; m * n];
    match (sa, sb) {
        (CpuStorage::F32(x), CpuStorage::BF16(w)) => {
            let x = contiguous_slice(x, al, "input")?;
            if p.mkl_bf16 {
                let mut y = zeros();
                let xb = to_bf16_bits(x);
                match packed.filter(|_| layout == BLayout::Nk) {
                    Some(pk) => pk.matmul(&xb, m, &mut y).map_err(mkl_err)?,
                    None => {
                        let w = bf16_bits(contiguous_slice(w, bl, "weight")?);
                        mkl::gemm_bf16(&xb, w, layout, mnk, &mut y, p.bf16_split())
                            .map_err(mkl_err)?
                    }
                }
                Ok(CpuStorage::F32(y))
            } else {
                // candle's bf16 matmul on the rounded input, widened back.
                let xb = CpuStorage::BF16(from_f32_to_bf16(x));
                let yb = candle_matmul(&xb, &Layout::contiguous((m, k)), sb, bl, layout, mnk)?;
                yb.to_dtype(&Layout::contiguous((m, n)), DType::F32)
            }
        }
        (CpuStorage::BF16(x), CpuStorage::BF16(w)) if p.mkl_bf16 => {
            let mut y = zeros();
            let xb = bf16_bits(contiguous_slice(x, al, "input")?);
            match packed.filter(|_| layout == BLayout::Nk) {
                Some(pk) => pk.matmul(xb, m, &mut y).map_err(mkl_err)?,
                None => {
                    let w = bf16_bits(contiguous_slice(w, bl, "weight")?);
                    mkl::gemm_bf16(xb, w, layout, mnk, &mut y, p.bf16_split()).map_err(mkl_err)?
                }
            }
            Ok(CpuStorage::BF16(from_f32_to_bf16(&y)))
        }
        (CpuStorage::F32(x), CpuStorage::F32(w)) if p.mkl_f32 => {
            let (x, w) = (
                contiguous_slice(x, al, "input")?,
                contiguous_slice(w, bl, "weight")?,
            );
            let mut y = zeros();
            mkl::sgemm(x, w, layout, mnk, &mut y).map_err(mkl_err)?;
            Ok(CpuStorage::F32(y))
        }
        (CpuStorage::F32(x), CpuStorage::F32(w)) if layout == BLayout::Nk => {
            let (x, w) = (
                contiguous_slice(x, al, "input")?,
                contiguous_slice(w, bl, "weight")?,
            );
            let mut y = zeros();
            if blas::sgemm_x_wt(x, w, mnk, &mut y) {
                Ok(CpuStorage::F32(y))
            } else {
                candle_matmul(sa, al, sb, bl, layout, mnk)
            }
        }
        _ if sa.dtype() == sb.dtype() => candle_matmul(sa, al, sb, bl, layout, mnk),
        _ => Err(candle_core::Error::Msg(format!(
            "gemm: unsupported dtypes {:?} × {:?}",
            sa.dtype(),
            sb.dtype()
        ))),
    }
}

/// The output dtype of `x·W` for these operands: f32 for f32 activations over bf16 weights.
fn out_dtype(x: DType, w: DType) -> DType {
    if x == DType::F32 && w == DType::BF16 {
        DType::F32
    } else {
        w
    }
}

/// `y = x·Wᵀ` for `x: [m, k]`, `w: [n, k]`, both contiguous, on the CPU.
struct XWt {
    packed: Option<Arc<PackedBf16>>,
}

impl CustomOp2 for XWt {
    fn name(&self) -> &'static str {
        "gemm-x-wt"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (m, k) = xl.shape().dims2()?;
        let (n, k2) = wl.shape().dims2()?;
        if k != k2 {
            return Err(candle_core::Error::Msg(format!("gemm x·Wᵀ: k {k} vs {k2}")));
        }
        let y = cpu_gemm(
            (xs, xl),
            (ws, wl),
            BLayout::Nk,
            (m, n, k),
            self.packed.as_deref(),
        )?;
        Ok((y, Shape::from((m, n))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        // Each gradient only for an operand that leads back to a `Var`: a frozen operand's
        // gradient would be computed and never read (candle's backward drops it unstored).
        let dx = needs_grad(x)
            .then(|| x_w(grad, w)?.to_dtype(x.dtype()))
            .transpose()?;
        let dw = needs_grad(w)
            .then(|| {
                let g = grad.to_dtype(x.dtype())?;
                at_b(&g, x)?.to_dtype(w.dtype())
            })
            .transpose()?;
        Ok((dx, dw))
    }
}

/// `y = g·W` for `g: [m, n]`, `w: [n, k]` on the CPU (the input gradient of [`XWt`]).
struct XW;

impl CustomOp2 for XW {
    fn name(&self) -> &'static str {
        "gemm-x-w"
    }

    fn cpu_fwd(
        &self,
        gs: &CpuStorage,
        gl: &Layout,
        ws: &CpuStorage,
        wl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (m, n) = gl.shape().dims2()?;
        let (n2, k) = wl.shape().dims2()?;
        if n != n2 {
            return Err(candle_core::Error::Msg(format!("gemm x·W: n {n} vs {n2}")));
        }
        // Here the product's inner dimension is `n` and its output width `k`.
        let y = cpu_gemm((gs, gl), (ws, wl), BLayout::Kn, (m, k, n), None)?;
        Ok((y, Shape::from((m, k))))
    }

    fn bwd(
        &self,
        g: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dg = needs_grad(g)
            .then(|| x_wt(grad, w)?.to_dtype(g.dtype()))
            .transpose()?;
        let dw = needs_grad(w)
            .then(|| {
                let up = grad.to_dtype(g.dtype())?;
                at_b(g, &up)?.to_dtype(w.dtype())
            })
            .transpose()?;
        Ok((dg, dw))
    }
}

/// Whether autograd reaches `t`: a `Var`, or a tensor computed from one.
pub fn needs_grad(t: &Tensor) -> bool {
    t.track_op()
}

fn cpu_2d_operands(x: &Tensor, w: &Tensor) -> bool {
    let mixed_ok = x.dtype() == w.dtype() || (x.dtype() == DType::F32 && w.dtype() == DType::BF16);
    super::paths::fast_cpu(x.device())
        && w.device().is_cpu()
        && mixed_ok
        && x.rank() == 2
        && w.rank() == 2
        && x.dims()
            .iter()
            .chain(w.dims())
            .all(|&d| d <= i32::MAX as usize)
}

fn contiguous(t: &Tensor) -> Result<Tensor> {
    if t.is_contiguous() {
        Ok(t.clone())
    } else {
        t.contiguous()
    }
}

/// `x·Wᵀ` for a 2-D `x` and a `[n, k]` `w`. On the CPU through `XWt` (MKL, OpenBLAS or candle,
/// see the module doc; no gradient for a frozen operand); elsewhere candle's matmul. An f32 `x`
/// over a bf16 `w` gives f32.
pub fn x_wt(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    x_wt_packed(x, w, None)
}

/// As [`x_wt`], with `packed` (from [`pack`] of this `w`) serving the forward product.
pub fn x_wt_packed(x: &Tensor, w: &Tensor, packed: Option<&Arc<PackedBf16>>) -> Result<Tensor> {
    if !cpu_2d_operands(x, w) {
        let xw = x.to_dtype(w.dtype())?;
        return xw
            .matmul(&w.t()?)?
            .to_dtype(out_dtype(x.dtype(), w.dtype()));
    }
    let op = XWt {
        packed: packed.cloned(),
    };
    contiguous(x)?.apply_op2(&contiguous(w)?, op)
}

/// `g·W` for a 2-D `g: [m, n]` and `w: [n, k]`, through the same path as [`x_wt`].
pub fn x_w(g: &Tensor, w: &Tensor) -> Result<Tensor> {
    if !cpu_2d_operands(g, w) {
        let gw = g.to_dtype(w.dtype())?;
        return gw.matmul(w)?.to_dtype(out_dtype(g.dtype(), w.dtype()));
    }
    contiguous(g)?.apply_op2(&contiguous(w)?, XW)
}

/// Batched `C = A·op(B)` over the two leading axes of 4-D f32 tensors on the CPU (attention's
/// products): `a: [b0, b1, m, k]`, `b: [b0, b1, n, k]` (`Nk`) or `[b0, b1, k, n]` (`Kn`).
struct BatchedMatmul(BLayout);

impl CustomOp2 for BatchedMatmul {
    fn name(&self) -> &'static str {
        "gemm-batched"
    }

    fn cpu_fwd(
        &self,
        sa: &CpuStorage,
        al: &Layout,
        sb: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b0, b1, m, k) = al.shape().dims4()?;
        let (c0, c1, r, c) = bl.shape().dims4()?;
        let (n, kb) = match self.0 {
            BLayout::Nk => (r, c),
            BLayout::Kn => (c, r),
        };
        if (b0, b1, k) != (c0, c1, kb) {
            return Err(candle_core::Error::Msg(format!(
                "gemm batched: {:?} × {:?}",
                al.shape(),
                bl.shape()
            )));
        }
        let (a, b) = f32_operands((sa, al), (sb, bl), "gemm batched")?;
        let mut y = vec![0f32; b0 * b1 * m * n];
        if m * n > 0 {
            // Batches in parallel; each product also splits its columns (rayon nests).
            y.par_chunks_mut(m * n)
                .zip(a.par_chunks(m * k.max(1)))
                .zip(b.par_chunks(n * k.max(1)))
                .try_for_each(|((c, a), b)| mkl::sgemm(a, b, self.0, (m, n, k), c))
                .map_err(mkl_err)?;
        }
        Ok((CpuStorage::F32(y), Shape::from((b0, b1, m, n))))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (da, db) = match self.0 {
            // C = A·Bᵀ: dA = G·B, dB = Gᵀ·A.
            BLayout::Nk => (
                needs_grad(a).then(|| bmm(g, b, BLayout::Kn)).transpose()?,
                needs_grad(b).then(|| at_b(g, a)).transpose()?,
            ),
            // C = A·B: dA = G·Bᵀ, dB = Aᵀ·G.
            BLayout::Kn => (
                needs_grad(a).then(|| bmm(g, b, BLayout::Nk)).transpose()?,
                needs_grad(b).then(|| at_b(a, g)).transpose()?,
            ),
        };
        Ok((da, db))
    }
}

/// `C = Aᵀ·B` for f32 CPU operands over the same leading axes: `a: [.., m, n]`, `b: [.., m, k]`
/// → `[.., n, k]`, reading `A` transposed in place ([`sgemm_into`]; MKL when linked). The
/// weight gradient `dW = dYᵀ·X` of a product and attention's key and value gradients, which
/// otherwise cost a strided copy of the transpose and candle's own gemm. Backward only: it
/// records no graph.
struct TransposedLhs;

impl CustomOp2 for TransposedLhs {
    fn name(&self) -> &'static str {
        "gemm-at-b"
    }

    fn cpu_fwd(
        &self,
        sa: &CpuStorage,
        al: &Layout,
        sb: &CpuStorage,
        bl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (ad, bd) = (al.shape().dims(), bl.shape().dims());
        let r = ad.len();
        if r < 2 || bd.len() != r || ad[..r - 1] != bd[..r - 1] {
            return Err(candle_core::Error::Msg(format!(
                "gemm Aᵀ·B: {:?} × {:?}",
                al.shape(),
                bl.shape()
            )));
        }
        let (a, b) = f32_operands((sa, al), (sb, bl), "gemm Aᵀ·B")?;
        let (m, n, k) = (ad[r - 2], ad[r - 1], bd[r - 1]);
        let mut dims = ad[..r - 2].to_vec();
        dims.extend([n, k]);
        let mut c = vec![0f32; dims.iter().product()];
        if n * k > 0 {
            c.par_chunks_mut(n * k)
                .zip(a.par_chunks((m * n).max(1)))
                .zip(b.par_chunks((m * k).max(1)))
                .try_for_each(|((c, a), b)| {
                    let at = mkl::Strided {
                        data: a,
                        ld: n,
                        trans: true,
                    };
                    let b = mkl::Strided {
                        data: b,
                        ld: k,
                        trans: false,
                    };
                    sgemm_into((n, k, m), at, b, 0.0, c, k)
                })
                .map_err(mkl_err)?;
        }
        Ok((CpuStorage::F32(c), Shape::from(dims)))
    }
}

/// `Aᵀ·B` over the last two axes (see `TransposedLhs`); other dtypes and devices through
/// candle's matmul.
pub fn at_b(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let ok = super::paths::fast_cpu(a.device())
        && b.device().is_cpu()
        && a.dtype() == DType::F32
        && b.dtype() == DType::F32
        && a.rank() >= 2
        && a.rank() == b.rank()
        && a.dims()
            .iter()
            .chain(b.dims())
            .all(|&d| d <= i32::MAX as usize);
    if !ok {
        return a.t()?.matmul(b);
    }
    contiguous(a)?.apply_op2_no_bwd(&contiguous(b)?, &TransposedLhs)
}

/// `C[m, n] = op(A)·op(B) + beta·C` in f32 on strided operands (`C` row-major with leading
/// dimension `ldc`), on the CPU: MKL's sgemm when linked ([`mkl::sgemm_strided`]), else the
/// `gemm` crate candle's own CPU matmul runs on. Inference kernels only (no autograd).
pub fn sgemm_into(
    mnk: (usize, usize, usize),
    a: mkl::Strided<'_>,
    b: mkl::Strided<'_>,
    beta: f32,
    c: &mut [f32],
    ldc: usize,
) -> std::result::Result<(), mkl::MklError> {
    if path().mkl_f32 {
        mkl::sgemm_strided(mnk, a, b, beta, c, ldc)
    } else {
        portable_sgemm_into(mnk, a, b, beta, c, ldc)
    }
}

/// [`sgemm_into`] through the `gemm` crate.
fn portable_sgemm_into(
    mnk: (usize, usize, usize),
    a: mkl::Strided<'_>,
    b: mkl::Strided<'_>,
    beta: f32,
    c: &mut [f32],
    ldc: usize,
) -> std::result::Result<(), mkl::MklError> {
    let (m, n, k) = mnk;
    // The MKL route's bounds, so the raw pointers below stay in range.
    mkl::check_strided(mnk, &a, &b, c.len(), ldc)?;
    if m == 0 || n == 0 {
        return Ok(());
    }
    // (row stride, column stride) of op(X) in elements.
    let strides = |s: &mkl::Strided<'_>| {
        if s.trans {
            (1isize, s.ld as isize)
        } else {
            (s.ld as isize, 1isize)
        }
    };
    let ((a_rs, a_cs), (b_rs, b_cs)) = (strides(&a), strides(&b));
    // SAFETY: every operand's span was checked above; `gemm` computes
    // dst = alpha·dst + beta·lhs·rhs, reading dst only when `read_dst`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            ldc as isize,
            beta != 0.0,
            a.data.as_ptr(),
            a_cs,
            a_rs,
            b.data.as_ptr(),
            b_cs,
            b_rs,
            beta,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::Rayon(rayon::current_num_threads()),
        )
    };
    Ok(())
}

/// `a·bᵀ` (`Nk`) or `a·b` (`Kn`) for 4-D `a: [b0, b1, m, k]` and `b` (`[b0, b1, n, k]` or
/// `[b0, b1, k, n]`): MKL's sgemm per batch for f32 on the CPU when linked, else candle's
/// matmul. Differentiable either way.
pub fn bmm(a: &Tensor, b: &Tensor, layout: BLayout) -> Result<Tensor> {
    let mkl_ok = path().mkl_f32
        && super::paths::fast_cpu(a.device())
        && b.device().is_cpu()
        && a.dtype() == DType::F32
        && b.dtype() == DType::F32
        && a.rank() == 4
        && b.rank() == 4
        && a.dims()
            .iter()
            .chain(b.dims())
            .all(|&d| d <= i32::MAX as usize);
    if !mkl_ok {
        return match layout {
            BLayout::Nk => a.matmul(&b.t()?),
            BLayout::Kn => a.matmul(b),
        };
    }
    contiguous(a)?.apply_op2(&contiguous(b)?, BatchedMatmul(layout))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    /// Both routes of [`sgemm_into`] (MKL when linked, the `gemm` crate) on operands inside
    /// larger buffers, every transpose combination, beta 0 and 1, against an f64 reference.
    #[test]
    fn strided_sgemm_matches_reference() {
        let (m, n, k) = (13, 70, 9);
        let vals = |len: usize, seed: u32| -> Vec<f32> {
            (0..len)
                .map(|i| (((i as u32).wrapping_mul(2654435761) ^ seed) % 997) as f32 / 498.0 - 1.0)
                .collect()
        };
        let (lda, ldb, ldc) = (k.max(m) + 3, n.max(k) + 5, n + 7);
        let a = vals(lda * k.max(m), 1);
        let b = vals(ldb * n.max(k), 2);
        let c0 = vals(ldc * m, 3);
        for (ta, tb, beta) in [
            (false, false, 0.0),
            (false, true, 1.0),
            (true, false, 1.0),
            (true, true, 0.0),
        ] {
            let at = |i: usize, p: usize| if ta { a[p * lda + i] } else { a[i * lda + p] };
            let bt = |p: usize, j: usize| if tb { b[j * ldb + p] } else { b[p * ldb + j] };
            let sa = mkl::Strided {
                data: &a,
                ld: lda,
                trans: ta,
            };
            let sb = mkl::Strided {
                data: &b,
                ld: ldb,
                trans: tb,
            };
            type Route = fn(
                (usize, usize, usize),
                mkl::Strided<'_>,
                mkl::Strided<'_>,
                f32,
                &mut [f32],
                usize,
            ) -> std::result::Result<(), mkl::MklError>;
            let mut routes: Vec<(&str, Route)> = vec![("gemm crate", portable_sgemm_into)];
            if mkl::LINKED {
                routes.push(("mkl", mkl::sgemm_strided));
            }
            for (name, route) in routes {
                let mut c = c0.clone();
                route((m, n, k), sa, sb, beta, &mut c, ldc).unwrap();
                for i in 0..m {
                    for j in 0..ldc {
                        let want = if j < n {
                            let dot: f64 = (0..k).map(|p| at(i, p) as f64 * bt(p, j) as f64).sum();
                            dot + beta as f64 * c0[i * ldc + j] as f64
                        } else {
                            // Columns past n belong to someone else: untouched.
                            c0[i * ldc + j] as f64
                        };
                        let got = c[i * ldc + j] as f64;
                        assert!(
                            (got - want).abs() < 1e-5,
                            "{name} ta {ta} tb {tb}: {got} vs {want}"
                        );
                    }
                }
            }
        }
        let short = mkl::Strided {
            data: &a[..5],
            ld: lda,
            trans: false,
        };
        let sb = mkl::Strided {
            data: &b,
            ld: ldb,
            trans: false,
        };
        let mut c = c0.clone();
        assert!(sgemm_into((m, n, k), short, sb, 0.0, &mut c, ldc).is_err());
    }

    fn det(shape: (usize, usize), seed: u64) -> Result<Tensor> {
        let t = crate::nn::gradcheck::det_tensor(&[shape.0, shape.1], seed)?;
        t.to_dtype(DType::F32)
    }

    fn max_abs(a: &Tensor, b: &Tensor) -> Result<f32> {
        (a.to_dtype(DType::F32)? - b.to_dtype(DType::F32)?)?
            .abs()?
            .flatten_all()?
            .max(0)?
            .to_scalar::<f32>()
    }

    #[test]
    fn path_is_described() {
        let p = path();
        println!("gemm path: {}", p.description);
        assert!(p.description.starts_with("bf16: "));
        assert_eq!(
            p.mkl_f32,
            mkl::LINKED && !p.description.contains("ATVLA_GEMM")
        );
    }

    #[test]
    fn bf16_rounding_matches_half() {
        let xs = [
            0.0f32,
            -0.0,
            1.0,
            // Ties between two bf16 values: one rounds down to even, one up.
            f32::from_bits(0x3f80_8000),
            f32::from_bits(0x3f81_8000),
            -3.3e38,
            f32::INFINITY,
            1e-40,
            65504.0,
            0.1,
        ];
        let got = to_bf16_bits(&xs);
        for (x, g) in xs.iter().zip(&got) {
            assert_eq!(*g, half::bf16::from_f32(*x).to_bits(), "{x}");
        }
        assert!(half::bf16::from_bits(to_bf16_bits(&[f32::NAN])[0]).is_nan());
    }

    /// f32 activations over a bf16 weight: the product of the bf16-rounded operands in f32,
    /// plain and packed, forward and input gradient; the packed weight is used when present.
    #[test]
    fn mixed_bf16_matches_f32_product_of_rounded_inputs() -> Result<()> {
        let x = (det((37, 70), 1)? * 2.0)?;
        let w = det((130, 70), 2)?.to_dtype(DType::BF16)?;
        let xr = x.to_dtype(DType::BF16)?.to_dtype(DType::F32)?;
        let want = xr.matmul(&w.to_dtype(DType::F32)?.t()?)?;
        let plain = x_wt(&x, &w)?;
        assert_eq!(plain.dtype(), DType::F32);
        // MKL: f32 sums of 70 products of size ≤ 2 (≈1e-5). candle's fallback rounds the
        // product to bf16: 2⁻⁸ relative of outputs up to ≈20.
        let tol = if path().mkl_bf16 { 1e-4 } else { 0.1 };
        assert!(max_abs(&plain, &want)? < tol);
        let packed = pack(&w)?;
        assert_eq!(packed.is_some(), path().bf16_native);
        let y = x_wt_packed(&x, &w, packed.as_ref())?;
        assert!(max_abs(&y, &want)? < tol);
        // dX = g·W through the frozen bf16 weight.
        let xv = Var::from_tensor(&x)?;
        let g = x_wt_packed(xv.as_tensor(), &w, packed.as_ref())?
            .sum_all()?
            .backward()?;
        assert!(g.get(&w).is_none());
        let gx = g.get(xv.as_tensor()).expect("x is a Var");
        assert_eq!(gx.dtype(), DType::F32);
        let ones = Tensor::ones((37, 130), DType::F32, &Device::Cpu)?;
        let want_gx = ones.matmul(&w.to_dtype(DType::F32)?)?;
        assert!(max_abs(gx, &want_gx)? < tol);
        Ok(())
    }

    /// A `Var` weight is never packed (its pack would go stale), and gets its gradient in its
    /// own dtype.
    #[test]
    fn var_weight_is_not_packed_and_gets_its_gradient() -> Result<()> {
        let w = Var::from_tensor(&det((9, 5), 3)?.to_dtype(DType::BF16)?)?;
        assert!(pack(w.as_tensor())?.is_none());
        let x = det((4, 5), 4)?;
        let g = x_wt(&x, w.as_tensor())?.sum_all()?.backward()?;
        let gw = g.get(w.as_tensor()).expect("W is a Var");
        assert_eq!(gw.dtype(), DType::BF16);
        let want = Tensor::ones((4, 9), DType::F32, &Device::Cpu)?
            .t()?
            .matmul(&x)?;
        // One bf16 rounding of values up to ≈4.
        assert!(max_abs(gw, &want)? < 4.0 * 2f32.powi(-8));
        Ok(())
    }

    /// `x_w` against candle's matmul in f32 and f64, with its own backward.
    #[test]
    fn x_w_matches_candle() -> Result<()> {
        let g = det((6, 11), 5)?;
        let w = det((11, 3), 6)?;
        assert!(max_abs(&x_w(&g, &w)?, &g.matmul(&w)?)? < 1e-5);
        let (g64, w64) = (g.to_dtype(DType::F64)?, w.to_dtype(DType::F64)?);
        let a = x_w(&g64, &w64)?.flatten_all()?.to_vec1::<f64>()?;
        let b = g64.matmul(&w64)?.flatten_all()?.to_vec1::<f64>()?;
        assert_eq!(a, b);
        let gv = Var::from_tensor(&g)?;
        let grads = x_w(gv.as_tensor(), &w)?.sum_all()?.backward()?;
        let dg = grads.get(gv.as_tensor()).expect("g is a Var");
        let want = Tensor::ones((6, 3), DType::F32, &Device::Cpu)?.matmul(&w.t()?)?;
        assert!(max_abs(dg, &want)? < 1e-5);
        Ok(())
    }

    /// Batched products against candle's matmul, forward and both gradients, both layouts.
    #[test]
    fn bmm_matches_candle_matmul() -> Result<()> {
        let d = Device::Cpu;
        let a = Tensor::randn(0f32, 1.0, (2, 3, 5, 7), &d)?;
        let bn = Tensor::randn(0f32, 1.0, (2, 3, 70, 7), &d)?;
        let bk = Tensor::randn(0f32, 1.0, (2, 3, 7, 70), &d)?;
        for (b, layout) in [(&bn, BLayout::Nk), (&bk, BLayout::Kn)] {
            let want_fn = |a: &Tensor, b: &Tensor| match layout {
                BLayout::Nk => a.matmul(&b.t()?),
                BLayout::Kn => a.matmul(b),
            };
            // f32 sums of 7 products of N(0,1) values.
            assert!(max_abs(&bmm(&a, b, layout)?, &want_fn(&a, b)?)? < 1e-5);
            let (av, bv) = (Var::from_tensor(&a)?, Var::from_tensor(b)?);
            let w = Tensor::randn(0f32, 1.0, (2, 3, 5, 70), &d)?;
            let g1 = (bmm(av.as_tensor(), bv.as_tensor(), layout)? * &w)?
                .sum_all()?
                .backward()?;
            let g2 = (want_fn(av.as_tensor(), bv.as_tensor())? * &w)?
                .sum_all()?
                .backward()?;
            for v in [&av, &bv] {
                let (x, y) = (
                    g1.get(v.as_tensor()).expect("grad"),
                    g2.get(v.as_tensor()).expect("grad"),
                );
                assert!(max_abs(x, y)? < 1e-4, "{layout:?}");
            }
        }
        Ok(())
    }

    /// `Aᵀ·B` against an f64 reference, 2-D and batched 4-D (an empty inner axis included),
    /// and as the weight gradient of `x_wt`.
    #[test]
    fn at_b_matches_f64_reference() -> Result<()> {
        let d = Device::Cpu;
        for dims in [vec![9usize], vec![2, 3, 9], vec![2, 0]] {
            let r = dims.len();
            let (lead, m) = (&dims[..r - 1], dims[r - 1]);
            let shape = |last: usize| [lead, &[m, last][..]].concat();
            // A `Var` operand: the product must still record no graph.
            let a = Var::from_tensor(&Tensor::randn(0f32, 1.0, shape(70), &d)?)?;
            let a = a.as_tensor();
            let b = Tensor::randn(0f32, 1.0, shape(5), &d)?;
            let got = at_b(a, &b)?;
            let want = a
                .to_dtype(DType::F64)?
                .t()?
                .matmul(&b.to_dtype(DType::F64)?)?;
            assert_eq!(got.dims(), [lead, &[70, 5][..]].concat().as_slice());
            assert!(
                got.to_dtype(DType::F64)?
                    .sub(&want)?
                    .abs()?
                    .flatten_all()?
                    .max(0)?
                    .to_scalar::<f64>()?
                    < 1e-5
            );
            assert!(!got.track_op());
        }
        let x = det((6, 11), 7)?;
        let w = Var::from_tensor(&det((4, 11), 8)?)?;
        let up = det((6, 4), 9)?;
        let grads = (x_wt(&x, w.as_tensor())? * &up)?.sum_all()?.backward()?;
        let want = up.t()?.matmul(&x)?;
        assert!(max_abs(grads.get(w.as_tensor()).expect("w is a Var"), &want)? < 1e-5);
        Ok(())
    }

    #[test]
    fn activations_are_f32_on_cpu_for_half_weights() {
        let cpu = Device::Cpu;
        assert_eq!(activation_dtype(DType::BF16, &cpu), DType::F32);
        assert_eq!(activation_dtype(DType::F32, &cpu), DType::F32);
        assert_eq!(activation_dtype(DType::F64, &cpu), DType::F64);
    }
}
