//! One pool of compute threads for training.
//!
//! candle's CPU backend runs its large element-wise ops (`binary_map_vec_par`,
//! `unary_map_vec_par`: ≥ 64 Ki elements) on a thread pool of its own (candle-core 0.11.1
//! `src/utils.rs` `BarrierPool`, `CANDLE_NUM_THREADS − 1` workers that spin 25 000 times before
//! parking, every caller serialised by one lock), beside rayon's pool where our kernels and MKL's
//! column blocks run. Both pools spin on the same cores, and the row shards of a training step
//! (a batch's rows computed on several threads at once, atvla-train's `StepOptions::shards`)
//! queue on that lock: on
//! the demo's π0 two shards ran *slower* than one (0.12–0.15 s against 0.10–0.12 s per step of
//! 8 samples on 2 cores), and 0.067–0.079 s with candle's element-wise ops on the calling
//! thread (`examples/bench_train --preset demo --full --shards 2`, runs interleaved). A
//! real-size LoRA step (batch 1, bf16 base) took 43.5 and 46.5 s with candle's pool and 44.9
//! and 40.6 s without: its time is in the products, which run on rayon either way.

/// The environment variable candle sizes its element-wise pool from.
pub const CANDLE_THREADS: &str = "CANDLE_NUM_THREADS";

/// Runs candle's element-wise ops on the calling thread (`CANDLE_NUM_THREADS=1`), unless the
/// environment already sets it. Call at start-up of a training process, before any candle op
/// and before other threads start (candle reads the variable once, when its pool is first
/// used). Returns whether it set the variable.
pub fn elementwise_on_calling_thread() -> bool {
    if std::env::var_os(CANDLE_THREADS).is_some() {
        return false;
    }
    std::env::set_var(CANDLE_THREADS, "1");
    true
}
