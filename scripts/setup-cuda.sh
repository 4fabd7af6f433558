#!/usr/bin/env bash
# The CUDA toolkit pieces that `cargo build -p atvla-cli --features cuda` needs, from PyPI (NVIDIA's
# wheels, exactly pinned), for a machine with no GPU and no system CUDA: compiling needs no GPU.
# Idempotent: once installed it only checks a stamp. Then `source scripts/cuda-env.sh` (or
# scripts/build-cuda.sh, which does both).
#
# What needs what (candle 0.11.1, cudarc 0.19.10):
#  - candle-kernels' build script (cudaforge) runs nvcc: every kernel to PTX, and the MoE / GGUF
#    kernels to SASS in a static library; so nvcc, cudafe++, ptxas, fatbinary (nvidia-cuda-nvcc),
#    cicc + libdevice (nvidia-nvvm), the crt/ headers (nvidia-cuda-crt), cuda_runtime.h /
#    cuda_fp16.h / cuda_bf16.h (nvidia-cuda-runtime) and thrust (nvidia-cuda-cccl). nvcc uses the
#    system g++ as host compiler.
#  - cudarc's build script runs `nvcc --version` to pick its CUDA API (13.4 here; cudarc 0.19.10
#    knows 11.4 to 13.4, and PyPI's CUDA 12 nvcc wheels ship ptxas only, no nvcc).
#  - candle enables cudarc's `dynamic-linking`: the binary links libcuda, libnvrtc, libcurand,
#    libcublas, libcublasLt and (candle-kernels) libcudart. All but libcuda come from the wheels
#    below; `.cuda/lib` gets the unversioned `libX.so` names the linker looks for.
#  - libcuda is the driver's library: no wheel has it. The CUDA toolkit ships a link-only stub
#    (lib64/stubs/libcuda.so) for building on machines without a driver; this script makes the
#    same kind of file: every `cu*` entry point of the wheel's cuda.h, each returning
#    CUDA_ERROR_STUB_LIBRARY (34), with the soname libcuda.so.1, in `.cuda/lib/stubs`. The binary
#    then needs libcuda.so.1, which on a GPU machine is the installed driver's; the stub is never
#    on a library path at run time (scripts/cuda-env.sh puts `.cuda/lib` there, not its stubs/).
# Layout: the wheels go into the gitignored venv `.venv-cuda` (all under
# site-packages/nvidia/cu13); `.cuda` (gitignored) is the toolkit root the build tools expect:
# bin/ include/ nvvm/ lib/ (lib64 -> lib), symlinks into the venv. ~0.7 GB download, ~1.6 GB on disk.
set -euo pipefail
ROOT="$(cd "$(dirname "$0")/.." && pwd)"
CUDA_VENV="$ROOT/.venv-cuda"
CUDA_DIR="$ROOT/.cuda"
# CUDA 13.4 update 1, the versions NVIDIA's `cuda-toolkit==13.4.3` meta-package pins.
PKGS=(
  nvidia-cuda-nvcc==13.4.92
  nvidia-cuda-crt==13.4.92
  nvidia-nvvm==13.4.92
  nvidia-cuda-runtime==13.4.92
  nvidia-cuda-cccl==13.3.4.3.1
  nvidia-cuda-nvrtc==13.4.92
  nvidia-cublas==13.8.0.4
  nvidia-curand==10.4.4.72
)
TAG="$(printf '%s\n' "${PKGS[@]}" | sha1sum | cut -c1-12)"
STAMP=".cuda-$TAG"

install_wheels() {
  if [ -f "$CUDA_VENV/$STAMP" ] && [ -x "$(cu13_dir)/bin/nvcc" ]; then
    return
  fi
  echo "setup-cuda.sh: installing ${PKGS[*]} into $CUDA_VENV"
  rm -rf "$CUDA_VENV"
  python3 -m venv "$CUDA_VENV"
  # --no-deps: the list above is complete and exact (the wheels' own requirements are unpinned).
  "$CUDA_VENV/bin/pip" install -q --disable-pip-version-check --no-deps "${PKGS[@]}"
  touch "$CUDA_VENV/$STAMP"
}

cu13_dir() {
  local d
  for d in "$CUDA_VENV"/lib/python3*/site-packages/nvidia/cu13; do
    [ -d "$d" ] && { echo "$d"; return; }
  done
  echo "$CUDA_VENV/lib/python3/site-packages/nvidia/cu13"
}

# The link-only libcuda.so: one C function per `cu*` entry point that cuda.h (and the
# cuda*Typedefs.h headers) declare, under both
# the written name and the name its `#define`s map it to (cuCtxCreate -> cuCtxCreate_v4, ...),
# since the Rust bindings call the latter.
make_libcuda_stub() {
  local inc="$1" out="$2" tmp
  tmp="$(mktemp -d)"
  {
    grep -oE '\bcu[A-Z][A-Za-z0-9_]*[[:space:]]*\(' "$inc/cuda.h" | tr -d '( \t'
    # The profiler entry points (cuProfilerInitialize, ...), declared outside cuda.h.
    cat "$inc"/cuda*Typedefs.h | grep -oE '\bPFN_cu[A-Za-z0-9]+_v[0-9]+' | sed -E 's/^PFN_(.*)_v[0-9]+$/\1/'
  } | sort -u >"$tmp/names"
  {
    echo '#include "cuda.h"'
    sed 's/^/ATVLA_STUB_SYMBOL /' "$tmp/names"
  } >"$tmp/expand.c"
  cc -E -P -I"$inc" "$tmp/expand.c" | sed -n 's/^ATVLA_STUB_SYMBOL \([A-Za-z0-9_]*\).*/\1/p' >"$tmp/expanded"
  {
    echo '/* Link-only stand-in for the NVIDIA driver library, made by scripts/setup-cuda.sh. */'
    sort -u "$tmp/names" "$tmp/expanded" | grep -E '^cu[A-Z]' |
      sed 's/.*/int &(void) { return 34; \/* CUDA_ERROR_STUB_LIBRARY *\/ }/'
  } >"$tmp/libcuda_stub.c"
  mkdir -p "$(dirname "$out")"
  cc -shared -fPIC -O0 -w -Wl,-soname,libcuda.so.1 -o "$out" "$tmp/libcuda_stub.c"
  rm -rf "$tmp"
}

make_layout() {
  local cu13 f base
  cu13="$(cu13_dir)"
  if [ -f "$CUDA_DIR/$STAMP" ] && [ -f "$CUDA_DIR/lib/stubs/libcuda.so" ]; then
    return
  fi
  rm -rf "$CUDA_DIR"
  mkdir -p "$CUDA_DIR/lib"
  ln -s "$cu13/bin" "$CUDA_DIR/bin"
  ln -s "$cu13/include" "$CUDA_DIR/include"
  ln -s "$cu13/nvvm" "$CUDA_DIR/nvvm"
  ln -s lib "$CUDA_DIR/lib64"
  for f in "$cu13"/lib/*; do
    base="$(basename "$f")"
    ln -s "$f" "$CUDA_DIR/lib/$base"
    # libcublas.so.13 -> libcublas.so: the name `-lcublas` finds.
    case "$base" in
      *.so.*) ln -sf "$base" "$CUDA_DIR/lib/${base%%.so.*}.so" ;;
    esac
  done
  make_libcuda_stub "$CUDA_DIR/include" "$CUDA_DIR/lib/stubs/libcuda.so"
  touch "$CUDA_DIR/$STAMP"
}

command -v cc >/dev/null && command -v c++ >/dev/null || {
  echo "setup-cuda.sh: nvcc needs a host C/C++ compiler (apt-get install g++)" >&2
  exit 1
}
install_wheels
make_layout
"$CUDA_DIR/bin/nvcc" --version | tail -n 2
echo "setup-cuda.sh: toolkit at $CUDA_DIR; now: source scripts/cuda-env.sh"
