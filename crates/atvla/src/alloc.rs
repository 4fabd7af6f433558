//! Settings of mimalloc, the global allocator of the `atvla` binary and the benchmarks.
//!
//! mimalloc returns freed pages to the OS after `purge_delay` milliseconds (1 000 by default).
//! A training step frees and re-allocates the same activation and gradient buffers hundreds of
//! times a second, so with the default most of them came back as fresh pages the kernel had to
//! fault in and zero: 18 000–23 000 page faults per run of 25 demo-size steps and ≈10 % of the
//! step's samples in `perf` (`clear_page_erms`, `do_huge_pmd_anonymous_page`); 460–870 with a
//! 10 s delay (the higher count with the sgemm measurement the benchmark now ends with),
//! at the same peak RSS (memory freed and not reused for 10 s still goes back). Measured with
//! `RAYON_NUM_THREADS=1 perf stat -e page-faults target/release/examples/bench_train --preset
//! demo --full --dtype f32 --recompute off --batch 8 --steps 25`, with `MIMALLOC_PURGE_DELAY=1000`
//! (the default back) and without it.

use std::os::raw::c_long;

/// `mi_option_purge_delay`: its position in `mi_option_e` of mimalloc 3.3 (`include/mimalloc.h`
/// and the option table in `src/options.c` of libmimalloc-sys 0.1.49, pinned), which names no
/// Rust constant for it.
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

/// How long freed memory stays mapped for reuse before mimalloc returns it to the OS.
pub const PURGE_DELAY_MS: i64 = 10_000;

/// Keeps freed pages mapped for [`PURGE_DELAY_MS`]; call once at start-up. Harmless when
/// mimalloc is not the global allocator (it only sets mimalloc's option). An explicit
/// `MIMALLOC_PURGE_DELAY` in the environment wins.
pub fn keep_freed_pages() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_some() {
        return;
    }
    // SAFETY: `mi_option_set` only stores an integer in mimalloc's option table; it may be
    // called at any time from any thread.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, PURGE_DELAY_MS as c_long) }
}

/// The purge delay mimalloc uses now, in milliseconds.
pub fn purge_delay_ms() -> i64 {
    // SAFETY: reads an integer from mimalloc's option table.
    unsafe { libmimalloc_sys::mi_option_get(MI_OPTION_PURGE_DELAY) as i64 }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Index 15 is the purge delay: it holds the delay's default (1 000 ms in `src/options.c`;
    /// the header's comment still says 10) until set, and the set value reads back.
    #[test]
    fn the_option_index_is_the_purge_delay() {
        if std::env::var_os("MIMALLOC_PURGE_DELAY").is_some() {
            return;
        }
        assert_eq!(purge_delay_ms(), 1000);
        keep_freed_pages();
        assert_eq!(purge_delay_ms(), PURGE_DELAY_MS);
    }
}
