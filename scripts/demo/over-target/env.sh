# Sourced by this directory's scripts: from the repository root, the release `atvla` built and
# in $B, HERE (this directory), OUT (runs/over-target) and MODELS (demo/models) set, OUT made.
HERE=scripts/demo/over-target
OUT=${OUT:-runs/over-target}
MODELS=${MODELS:-demo/models}
cargo build --release -q -p atvla-cli
B=${CARGO_TARGET_DIR:-target}/release/atvla
mkdir -p "$OUT"
