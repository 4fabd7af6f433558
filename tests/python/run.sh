#!/usr/bin/env bash
# Runs the openpi-client compatibility tests against the real `atvla serve`.
#
#   tests/python/run.sh [pytest args]
#
# Default server under test: `atvla serve --embodiment libero --mode atvla --samples 4 --tau 0` on a
# random tiny AtVLA checkpoint with register tokens and a crop-position MLP (written here with
# `atvla dev init-random --preset tiny-atvla`), so that every reply must report a refinement. The
# stub_server example runs beside it for the tests that cover both servers.
#
# Overrides: $ATVLA_SERVER_CMD (a command line; "{port}" is replaced by a free port, or "--port N" is
# appended when it has no "{port}"), $ATVLA_SLOW_SERVER_CMD (placeholders "{port}" and "{sleep_ms}"),
# $ATVLA_EXPECT_REFINED (1: every reply must say fired/refined/box), $ATVLA_TEST_CHECKPOINT. Setting
# ATVLA_SERVER_CMD without the others tests that server without the refinement checks.
# Creates (once) a venv at $ATVLA_PY_VENV (default .venv-serve-tests at the repo root) with python3.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
VENV=${ATVLA_PY_VENV:-$ROOT/.venv-serve-tests}
PY=${PYTHON:-python3}
TARGET=${CARGO_TARGET_DIR:-$ROOT/target}

"$PY" -c 'import sys; assert sys.version_info >= (3, 10), sys.version' >/dev/null
if [ ! -x "$VENV/bin/python" ]; then
    "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --disable-pip-version-check -r "$ROOT/tests/python/requirements.txt"

cd "$ROOT"
# The stub always: some tests run against it beside the server under test.
# --workspace: the feature set scripts/test.sh and cargo test build with, so nothing rebuilds.
cargo build -q --workspace --example stub_server
if [ -z "${ATVLA_SERVER_CMD:-}" ]; then
    cargo build -q --workspace --bins
    ATVLA="$TARGET/debug/atvla"
    CKPT=${ATVLA_TEST_CHECKPOINT:-$TARGET/python-tests/tiny-atvla}
    rm -rf "$CKPT"
    "$ATVLA" dev init-random --preset tiny-atvla --seed 0 --out "$CKPT" >/dev/null
    TOK=$ROOT/crates/atvla/tests/fixtures/tokenizer/tokenizer.json
    SERVE="$ATVLA serve --checkpoint $CKPT --tokenizer $TOK --embodiment libero --mode atvla --samples 4 --tau 0 --device cpu --port {port}"
    export ATVLA_TEST_CHECKPOINT=$CKPT
    export ATVLA_SERVER_CMD=$SERVE
    export ATVLA_SLOW_SERVER_CMD="$SERVE --debug-delay-ms {sleep_ms}"
    export ATVLA_EXPECT_REFINED=1
fi
exec "$VENV/bin/python" -m pytest -q -p no:cacheprovider tests/python "$@"
