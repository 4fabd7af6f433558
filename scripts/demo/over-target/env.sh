# Sourced by this directory's scripts: from the repository root, the release `atvla` built and
# in $B, HERE (this directory), OUT (runs/over-target) and MODELS (demo/models) set, OUT made,
# and `evaluate` defined.
HERE=scripts/demo/over-target
OUT=${OUT:-runs/over-target}
MODELS=${MODELS:-demo/models}
cargo build --release -q -p atvla-cli
B=${CARGO_TARGET_DIR:-target}/release/atvla
mkdir -p "$OUT"
# `atvla eval sim` from the over-target start on 200 seeds into $OUT/eval/NAME, its table rows
# prefixed with NAME.
evaluate() { # name checkpoint mode [eval flags...]; SEED_START (default 100000) picks the seeds
  local name=$1 checkpoint=$2 mode=$3
  shift 3
  "$B" eval sim --checkpoint "$checkpoint" --mode "$mode" --start over-target --episodes 200 \
    --seed-start "${SEED_START:-100000}" --no-filmstrips --no-progress --out "$OUT/eval/$name" "$@" |
    grep '^| [A-Z]' | sed "s/^/$name /"
}
