# Source this (bash/zsh) after scripts/setup-cuda.sh: the environment in which
# `cargo build -p atvla-cli --features cuda` finds the PyPI CUDA toolkit in `.cuda`, and in which the
# built binary finds the CUDA libraries at run time.
#  - PATH, NVCC: nvcc for candle-kernels' build script (cudaforge) and for cudarc's version probe.
#  - CUDA_HOME, CUDA_ROOT: the toolkit root; cudarc adds its lib/ and lib/stubs/ to the link path.
#  - CUDA_COMPUTE_CAP: the GPU the kernels are compiled for; no GPU is there to ask at build time.
#    Default 90 (H100 / H200; cudaforge makes it sm_90a, which runs on compute capability 9.0
#    only). Set it before sourcing for another card, e.g. 80 for A100, 89 for L4 / L40S.
#  - LD_LIBRARY_PATH: libcublas, libcublasLt, libcurand, libnvrtc, libcudart for running
#    `atvla --device cuda`. Not lib/stubs: libcuda.so.1 must be the installed driver's.
_atvla_root="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")/.." && pwd)"
if [ ! -x "$_atvla_root/.cuda/bin/nvcc" ]; then
  echo "cuda-env.sh: no toolkit in $_atvla_root/.cuda; run scripts/setup-cuda.sh first" >&2
else
  export CUDA_HOME="$_atvla_root/.cuda"
  export CUDA_ROOT="$CUDA_HOME"
  export NVCC="$CUDA_HOME/bin/nvcc"
  export CUDA_COMPUTE_CAP="${CUDA_COMPUTE_CAP:-90}"
  case ":$PATH:" in *":$CUDA_HOME/bin:"*) ;; *) export PATH="$CUDA_HOME/bin:$PATH" ;; esac
  case ":${LD_LIBRARY_PATH:-}:" in
    *":$CUDA_HOME/lib:"*) ;;
    *) export LD_LIBRARY_PATH="$CUDA_HOME/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}" ;;
  esac
fi
unset _atvla_root
