#!/usr/bin/env bash
# GPU benchmark for a machine with an NVIDIA GPU, from the repository root:
#   bash benchmarks/gpu.sh [OUT_DIR]          (about 6-8 minutes on one H100-class GPU)
# 1. the torch reference model (what such a machine always has: torch + CUDA): edge with the shipped
#    weights ($CKPT, default checkpoints/matrack_edge.pt: the checkpoint the shipped graphs are exported from)
#    and base, fp32 / bf16 / fp16, eager and torch.compile, batch 1 -> gpu_torch.json
# 2. when onnxruntime-gpu is installed too: the two graphs on its CUDA (and TensorRT) providers.
# Tested on the CPU (benchmarks/gpu_torch.py --device cpu); not yet run on a GPU.
set -euo pipefail
out="${1:-results/gpu}"
mkdir -p "$out" "$out/models"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$out/gpu.csv" || true
python benchmarks/gpu_torch.py --configs edge,base --checkpoint "${CKPT:-checkpoints/matrack_edge.pt}" --frames 200 \
  --json "$out/gpu_torch.json"
python - <<'PY' || { echo "onnxruntime has no CUDAExecutionProvider here (pip install onnxruntime-gpu): torch rows only"; exit 0; }
import onnxruntime as ort, sys
provs = ort.get_available_providers()
print("providers:", provs)
sys.exit(0 if "CUDAExecutionProvider" in provs else 1)
PY
providers=$(python -c "import onnxruntime as o; print(','.join(p for p in ('TensorrtExecutionProvider','CUDAExecutionProvider') if p in o.get_available_providers()))")
for cfg in edge base; do
  if [ "$cfg" = edge ] && [ -f models/matrack_edge.onnx ]; then
    cp models/matrack_edge.onnx models/matrack_edge.ntc.onnx "$out/models/"
  else
    python export/export_onnx.py --config "$cfg" --random-init --seed 0 --out "$out/models"
  fi
  python export/quantize.py "$out/models/matrack_$cfg.onnx" --fp16
  python benchmarks/fps.py --model "$out/models/matrack_$cfg.onnx" --providers "$providers" --variants fp32,fp16 \
    --threads 1 --frames 300 --json "$out/fps_$cfg.json"
done
