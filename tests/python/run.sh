#!/usr/bin/env bash
# Runs the openpi-client compatibility tests against an atvla server.
#
#   tests/python/run.sh [pytest args]
#
# Server under test: $ATVLA_SERVER_CMD (a command line; "{port}" is replaced by a free port, or
# "--port N" is appended when it has no "{port}"). Default: the atvla-serve stub_server example.
# Tests that need a configurable slow policy use $ATVLA_SLOW_SERVER_CMD ("{port}" and "{sleep_ms}"
# placeholders), default: the stub_server example with --sleep-ms.
# Creates (once) a venv at $ATVLA_PY_VENV (default .venv-serve-tests at the repo root) with python3.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
VENV=${ATVLA_PY_VENV:-$ROOT/.venv-serve-tests}
PY=${PYTHON:-python3}

"$PY" -c 'import sys; assert sys.version_info >= (3, 10), sys.version' >/dev/null
if [ ! -x "$VENV/bin/python" ]; then
    "$PY" -m venv "$VENV"
fi
"$VENV/bin/python" -m pip install -q --disable-pip-version-check -r "$ROOT/tests/python/requirements.txt"

if [ -z "${ATVLA_SERVER_CMD:-}" ] || [ -z "${ATVLA_SLOW_SERVER_CMD:-}" ]; then
    (cd "$ROOT" && cargo build -q -p atvla-serve --example stub_server)
fi
cd "$ROOT"
exec "$VENV/bin/python" -m pytest -q -p no:cacheprovider tests/python "$@"
