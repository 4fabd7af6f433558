//! Optional OpenBLAS for the f32 matrix products of linear layers, when MKL was not linked
//! (see [`super::gemm`] for the path order).
//!
//! candle's CPU matmul (the `gemm` crate) is slow on the action expert's small products
//! (51 rows × 1024 × 4096: ≈110 GFLOP/s, against ≈155 for OpenBLAS on the same two cores;
//! `cargo run --release -p atvla --example kernels`). When an OpenBLAS shared library is present
//! (Debian `libopenblas0-pthread`), it is opened at run time; otherwise, or with
//! `ATVLA_BLAS=off`, candle's own kernel runs. Nothing links against it at build time.
//! The op itself, with its backward pass, is [`super::gemm::x_wt`] (re-exported here).

use std::sync::OnceLock;

pub use super::gemm::{needs_grad, x_wt};

type Sgemm = unsafe extern "C" fn(
    order: i32,
    trans_a: i32,
    trans_b: i32,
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
type SetThreads = unsafe extern "C" fn(n: i32);

const CBLAS_ROW_MAJOR: i32 = 101;
const CBLAS_NO_TRANS: i32 = 111;
const CBLAS_TRANS: i32 = 112;

struct Blas {
    sgemm: Sgemm,
    name: String,
    // Keeps the library mapped for the process lifetime.
    _lib: libloading::Library,
}

fn candidates() -> Vec<String> {
    match std::env::var("ATVLA_BLAS") {
        Ok(v) if v == "off" || v == "0" => Vec::new(),
        Ok(path) if !path.is_empty() => vec![path],
        _ => vec![
            "libopenblas.so.0".into(),
            "libopenblas.so".into(),
            "/usr/lib/x86_64-linux-gnu/libopenblas.so.0".into(),
        ],
    }
}

fn load() -> Option<Blas> {
    for name in candidates() {
        // SAFETY: loading OpenBLAS runs its initialisers, which only set up its thread pool.
        let Ok(lib) = (unsafe { libloading::Library::new(&name) }) else {
            continue;
        };
        // SAFETY: the symbols have the standard CBLAS / OpenBLAS C signatures declared above.
        let sgemm: Sgemm = match unsafe { lib.get::<Sgemm>(b"cblas_sgemm\0") } {
            Ok(f) => *f,
            Err(_) => continue,
        };
        if let Ok(set) = unsafe { lib.get::<SetThreads>(b"openblas_set_num_threads\0") } {
            let n = std::env::var("RAYON_NUM_THREADS")
                .ok()
                .and_then(|v| v.parse::<i32>().ok())
                .unwrap_or_else(|| {
                    std::thread::available_parallelism()
                        .map(|n| n.get() as i32)
                        .unwrap_or(1)
                });
            // SAFETY: plain setter of OpenBLAS's thread count.
            unsafe { set(n.max(1)) };
        }
        tracing::info!(library = %name, "using OpenBLAS for f32 linear layers");
        return Some(Blas {
            sgemm,
            name,
            _lib: lib,
        });
    }
    None
}

fn blas() -> Option<&'static Blas> {
    static BLAS: OnceLock<Option<Blas>> = OnceLock::new();
    BLAS.get_or_init(load).as_ref()
}

/// Name of the BLAS library in use, if any.
pub fn backend() -> Option<&'static str> {
    blas().map(|b| b.name.as_str())
}

/// `y = x·Wᵀ` in f32 through OpenBLAS (`x: [m, k]`, `w: [n, k]`, `y: [m, n]`, row-major), if a
/// library is loaded and the sizes fit its 32-bit integers; `false` leaves `y` untouched.
///
/// `ATVLA_BLAS=PATH` must name an LP64 (32-bit integer) CBLAS such as Debian's OpenBLAS or
/// `libmkl_rt` with its default interface; an ILP64 build would misread the arguments.
pub fn sgemm_x_wt(x: &[f32], w: &[f32], (m, n, k): (usize, usize, usize), y: &mut [f32]) -> bool {
    let Some(b) = blas() else {
        return false;
    };
    let fits = [m, n, k].iter().all(|&d| d <= i32::MAX as usize);
    if !fits || x.len() != m * k || w.len() != n * k || y.len() != m * n {
        return false;
    }
    if m == 0 || n == 0 || k == 0 {
        y.fill(0.0);
        return true;
    }
    // SAFETY: x is m·k, w is n·k, y is m·n, all row-major and in bounds (checked above).
    unsafe {
        (b.sgemm)(
            CBLAS_ROW_MAJOR,
            CBLAS_NO_TRANS,
            CBLAS_TRANS,
            m as i32,
            n as i32,
            k as i32,
            1.0,
            x.as_ptr(),
            k as i32,
            w.as_ptr(),
            k as i32,
            0.0,
            y.as_mut_ptr(),
            n as i32,
        )
    };
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Result, Tensor};

    fn max_abs(a: &Tensor, b: &Tensor) -> Result<f32> {
        (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()
    }

    /// The BLAS op against candle's matmul, forward and backward; only where a BLAS library
    /// was found (without one `x_wt` *is* candle's matmul and there is nothing to compare).
    #[test]
    fn blas_matches_candle_matmul_and_backward() -> Result<()> {
        let Some(name) = backend() else {
            println!("x_wt path: candle matmul (no BLAS library found; comparison skipped)");
            return Ok(());
        };
        println!("x_wt path: BLAS ({name})");
        let d = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (7, 33), &d)?;
        let w = Tensor::randn(0f32, 1.0, (19, 33), &d)?;
        // f32 sums of 33 N(0,1)² terms: both kernels round differently, far below 1e-4.
        assert!(max_abs(&x.matmul(&w.t()?)?, &x_wt(&x, &w)?)? < 1e-4);
        let xv = candle_core::Var::from_tensor(&x)?;
        let wv = candle_core::Var::from_tensor(&w)?;
        let g = x_wt(xv.as_tensor(), wv.as_tensor())?
            .sum_all()?
            .backward()?;
        let gx = g.get(xv.as_tensor()).expect("grad x");
        let gw = g.get(wv.as_tensor()).expect("grad w");
        let ones = Tensor::ones((7, 19), candle_core::DType::F32, &d)?;
        assert!(max_abs(gx, &ones.matmul(&w)?)? < 1e-4);
        assert!(max_abs(gw, &ones.t()?.matmul(&x)?)? < 1e-4);
        Ok(())
    }

    /// A frozen operand (a plain tensor) gets no `GradStore` entry, on the BLAS path (f32, when
    /// a library is loaded) and on candle's kernel (f64 always); the trainable operand's
    /// gradient is still exact.
    #[test]
    fn frozen_operand_gets_no_gradient() -> Result<()> {
        let d = Device::Cpu;
        for dtype in [candle_core::DType::F32, candle_core::DType::F64] {
            let x = Tensor::randn(0f32, 1.0, (6, 9), &d)?.to_dtype(dtype)?;
            let w = Tensor::randn(0f32, 1.0, (4, 9), &d)?.to_dtype(dtype)?;
            let ones = Tensor::ones((6, 4), dtype, &d)?;
            let tol = 1e-4;

            // Trainable x, frozen W.
            let xv = candle_core::Var::from_tensor(&x)?;
            let g = x_wt(xv.as_tensor(), &w)?.sum_all()?.backward()?;
            assert!(g.get(&w).is_none(), "{dtype:?}: frozen W got a gradient");
            let gx = g.get(xv.as_tensor()).expect("x is a Var");
            let diff = (gx - ones.matmul(&w)?)?.abs()?.flatten_all()?.max(0)?;
            assert!(diff.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()? < tol);

            // Frozen x, trainable W.
            let wv = candle_core::Var::from_tensor(&w)?;
            let g = x_wt(&x, wv.as_tensor())?.sum_all()?.backward()?;
            assert!(g.get(&x).is_none(), "{dtype:?}: frozen x got a gradient");
            let gw = g.get(wv.as_tensor()).expect("W is a Var");
            let diff = (gw - ones.t()?.matmul(&x)?)?.abs()?.flatten_all()?.max(0)?;
            assert!(diff.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()? < tol);
        }
        Ok(())
    }

    /// Off the BLAS path the op is candle's own kernel: bit-identical to `x.matmul(&w.t())`.
    #[test]
    fn candle_kernel_path_is_bitwise_candle_matmul() -> Result<()> {
        let d = Device::Cpu;
        let x = Tensor::randn(0f64, 1.0, (7, 33), &d)?;
        let w = Tensor::randn(0f64, 1.0, (19, 33), &d)?;
        let a = x.matmul(&w.t()?)?.flatten_all()?.to_vec1::<f64>()?;
        let b = x_wt(&x, &w)?.flatten_all()?.to_vec1::<f64>()?;
        assert_eq!(a, b);
        Ok(())
    }
}
