#!/usr/bin/env bash
# The project's test command (README): Rust tests, then the openpi-client and LIBERO checks.
# Installs what it needs (Python venvs from PyPI) on a fresh machine.
set -euo pipefail
cd "$(dirname "$0")/.."

echo "== cargo test (workspace)"
cargo test --workspace --locked

if [ -x tests/python/run.sh ]; then
  echo "== real openpi-client against atvla serve"
  tests/python/run.sh
fi
if [ -x scripts/libero/smoke.sh ]; then
  echo "== LIBERO smoke run against atvla serve"
  scripts/libero/smoke.sh
fi
