# Sourced by the GPU scripts: a fresh MPS control daemon on CUDA_MPS_PIPE_DIRECTORY (default
# /tmp/mps/pipe), and its stop. A daemon left by an earlier run whose clients were killed can refuse
# every new client ("no supported devices found for platform CUDA"), so `mps_start` quits whatever
# daemon owns the pipe folder before starting one; `mps_stop` at the end leaves none behind.
export CUDA_MPS_PIPE_DIRECTORY=${CUDA_MPS_PIPE_DIRECTORY:-/tmp/mps/pipe} CUDA_MPS_LOG_DIRECTORY=${CUDA_MPS_LOG_DIRECTORY:-/tmp/mps/log}
mps_stop() { command -v nvidia-cuda-mps-control >/dev/null && echo quit | nvidia-cuda-mps-control 2>/dev/null; sleep 1; }
mps_start() {
  command -v nvidia-cuda-mps-control >/dev/null || { echo "no nvidia-cuda-mps-control: plain processes"; return 1; }
  mkdir -p "$CUDA_MPS_PIPE_DIRECTORY" "$CUDA_MPS_LOG_DIRECTORY"
  mps_stop
  nvidia-cuda-mps-control -d && echo "MPS daemon started ($CUDA_MPS_PIPE_DIRECTORY)"
}
