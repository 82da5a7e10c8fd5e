#!/bin/bash
# The checks that need a CUDA GPU, as one short script (about 5 minutes on one H100):
#   bash benchmarks/gpu_check.sh OUT_DIR
# Needs a Python with a CUDA build of torch and the project installed (pip install -e ".[dev]").
# Writes OUT_DIR/gpu_tests.log (pytest -m gpu: CPU vs GPU grasps of the bundled model, a 1024-px
# MobileSAM + Rein training step, a one-GPU DDP step over NCCL) and OUT_DIR/benchmark_cuda.json
# (graspsam benchmark on the GPU: encoder, per-prompt decoder and end-to-end milliseconds at 1024 px).
set -u -o pipefail
out=${1:?usage: bash benchmarks/gpu_check.sh OUT_DIR}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.txt"
python -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)" | tee -a "$out/gpu.txt"
python -m pytest -q -m gpu tests/test_gpu.py -p no:cacheprovider 2>&1 | tee "$out/gpu_tests.log"
tests=$?
python -m graspsam benchmark --device cuda --backbone mobile_sam --backbone efficient_sam_vitt \
    --precision float32 --precision bfloat16 --repeats 20 --warmup 5 --json "$out/benchmark_cuda.json" \
    2>&1 | tee "$out/benchmark.log"
exit $((tests | $?))
