#!/usr/bin/env bash
# System packages the workspace uses at run time (Debian/Ubuntu), installed by both README
# commands (the test command calls this script; CI runs the test command). Idempotent, and it asks
# apt only when something is missing.
#  - libopenblas0-pthread: opened at run time by the f32 linear layers when present (faster sgemm).
#  - ffmpeg: `atvla-dataset` decodes LeRobot's MP4 (AV1) videos with the `ffmpeg` binary
#    (Debian's build links libdav1d), to raw RGB24 frames.
#  - python3-venv: for the MKL venv below (only if `python3 -m venv` does not work).
# Then Intel oneMKL from PyPI (mkl-static + mkl-include, exactly pinned) into the gitignored
# `.venv-mkl` at the repository root, unless $MKLROOT is set: `crates/atvla/build.rs` links it
# statically for the bf16 (AMX / AVX512-BF16) and f32 GEMMs of the linear layers
# (docs/cpu-speed.md). ~250 MB download, 1.3 GB on disk, once.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
MKL_VERSION=2026.2.0
MKL_VENV="$ROOT/.venv-mkl"

install_mkl() {
  if [ -n "${MKLROOT:-}" ]; then
    echo "setup-system.sh: MKLROOT=$MKLROOT is set; not installing MKL"
    return
  fi
  if [ -f "$MKL_VENV/.mkl-$MKL_VERSION" ] && [ -f "$MKL_VENV/lib/libmkl_core.a" ]; then
    return
  fi
  echo "setup-system.sh: installing mkl-static==$MKL_VERSION mkl-include==$MKL_VERSION into $MKL_VENV"
  rm -rf "$MKL_VENV"
  python3 -m venv "$MKL_VENV"
  "$MKL_VENV/bin/pip" install -q --disable-pip-version-check \
      "mkl-static==$MKL_VERSION" "mkl-include==$MKL_VERSION"
  touch "$MKL_VENV/.mkl-$MKL_VERSION"
  # build.rs decides at build time: rebuild the crate that links MKL.
  touch "$ROOT/crates/atvla/build.rs"
}

PKGS=(libopenblas0-pthread ffmpeg)
python3 -m venv --help >/dev/null 2>&1 && python3 -c "import ensurepip" 2>/dev/null || PKGS+=(python3-venv)
missing=()
for p in "${PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -eq 0 ]; then
  install_mkl
  exit 0
fi
if ! command -v apt-get >/dev/null 2>&1; then
  echo "setup-system.sh: no apt-get; install ${missing[*]} with your package manager" >&2
  exit 1
fi
SUDO=""
if [ "$(id -u)" != "0" ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
echo "setup-system.sh: installing ${missing[*]}"
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
install_mkl
