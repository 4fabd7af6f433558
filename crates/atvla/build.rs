//! Links Intel oneMKL statically when it is installed, for the bf16/f32 GEMMs of `nn::mkl`.
//!
//! Looked up in `$MKLROOT`, else in the repository's `.venv-mkl` (the PyPI wheels `mkl-static` and
//! `mkl-include`, installed by `scripts/setup-system.sh`). Found: `cfg(atvla_mkl)` is set and the
//! sequential MKL is linked (threads come from rayon, see `nn/mkl.rs`). Not found, or
//! `ATVLA_NO_MKL=1`: the crate builds without it and the linear layers run candle's matmul.

use std::path::{Path, PathBuf};

const LIBS: [&str; 3] = ["mkl_intel_lp64", "mkl_sequential", "mkl_core"];

fn mkl_lib_dir() -> Option<PathBuf> {
    let root = match std::env::var_os("MKLROOT") {
        Some(r) if !r.is_empty() => PathBuf::from(r),
        _ => Path::new(&std::env::var_os("CARGO_MANIFEST_DIR")?).join("../../.venv-mkl"),
    };
    let root = root.canonicalize().ok()?;
    let lib = root.join("lib");
    LIBS.iter()
        .all(|l| lib.join(format!("lib{l}.a")).is_file())
        .then_some(lib)
}

fn main() {
    println!("cargo:rustc-check-cfg=cfg(atvla_mkl)");
    println!("cargo:rerun-if-env-changed=MKLROOT");
    println!("cargo:rerun-if-env-changed=ATVLA_NO_MKL");
    println!("cargo:rerun-if-changed=build.rs");
    // The installer: re-run when it changes (a missing path would re-run this script every build).
    println!("cargo:rerun-if-changed=../../scripts/setup-system.sh");
    let off = std::env::var("ATVLA_NO_MKL").is_ok_and(|v| v == "1");
    let target_ok = std::env::var("CARGO_CFG_TARGET_ARCH").is_ok_and(|a| a == "x86_64")
        && std::env::var("CARGO_CFG_TARGET_OS").is_ok_and(|o| o == "linux");
    let Some(lib) = mkl_lib_dir().filter(|_| !off && target_ok) else {
        let why = if off {
            "ATVLA_NO_MKL=1"
        } else if !target_ok {
            "not x86_64 Linux"
        } else {
            "no $MKLROOT or .venv-mkl with mkl-static; run scripts/setup-system.sh, then \
             `touch crates/atvla/build.rs`"
        };
        println!(
            "cargo:warning=atvla: building without Intel MKL ({why}): linear layers use \
             candle's slower matmul"
        );
        return;
    };
    for l in LIBS {
        println!(
            "cargo:rerun-if-changed={}",
            lib.join(format!("lib{l}.a")).display()
        );
    }
    // The three archives reference each other, so they must be linked as one group
    // (`--start-group … --end-group`, as Intel's link-line advisor gives). A link argument from a
    // library's build script would not reach the binaries that depend on this crate; a library
    // does. So the group goes into a GNU ld implicit linker script named like an archive, which
    // the final link of every dependent binary reads (glibc's `libc.so` works the same way).
    let Some(out) = std::env::var_os("OUT_DIR").map(PathBuf::from) else {
        println!("cargo:warning=atvla: building without Intel MKL: OUT_DIR is not set");
        return;
    };
    let group = LIBS
        .iter()
        .map(|l| lib.join(format!("lib{l}.a")).display().to_string())
        .collect::<Vec<_>>()
        .join(" ");
    if let Err(e) = std::fs::write(out.join("libatvla_mkl.a"), format!("GROUP ( {group} )\n")) {
        println!(
            "cargo:warning=atvla: building without Intel MKL: cannot write its link script: {e}"
        );
        return;
    }
    println!("cargo:rustc-link-search=native={}", out.display());
    println!("cargo:rustc-link-lib=static:-bundle=atvla_mkl");
    for l in ["pthread", "m", "dl"] {
        println!("cargo:rustc-link-lib=dylib={l}");
    }
    println!("cargo:rustc-cfg=atvla_mkl");
}
