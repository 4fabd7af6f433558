#!/usr/bin/env bash
# The project's test command (README): Rust tests, then the real openpi client and the real LIBERO
# simulator against `atvla serve` running a tiny random policy. Installs the Python environments
# it needs from PyPI on a fresh machine.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== cargo test (workspace)"
cargo test --workspace --locked

echo "== build atvla"
cargo build --locked -p atvla-cli
TINY=crates/atvla/tests/fixtures/pi0/cam3_h50
TOK=crates/atvla/tests/fixtures/tokenizer/tokenizer.json
export ATVLA_SERVER_CMD="target/debug/atvla serve --checkpoint $TINY --tokenizer $TOK --adapter libero --samples 4 --tau 0 --port {port}"

echo "== real openpi-client against atvla serve (tiny random π0, gate firing every step)"
tests/python/run.sh

echo "== real LIBERO simulator against atvla serve: one libero_spatial episode, 3 replanning steps"
scripts/libero/run.sh --out target/libero-smoke -- --suite libero_spatial --tasks 0 --episodes 1 --max-replans 3 --strict
echo "test.sh: all passed"
