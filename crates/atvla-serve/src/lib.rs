//! openpi-compatible policy server.
