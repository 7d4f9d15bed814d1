#!/usr/bin/env bash
# GPU benchmark, prepared for a machine with an NVIDIA GPU and onnxruntime-gpu (CUDA, and TensorRT
# when present): base and edge, fp32 and fp16, one JSON each. Run from the repository root:
#   bash benchmarks/gpu.sh [OUT_DIR]
# Not yet run: no GPU was lent to the session that wrote it (see the README's Performance section).
set -euo pipefail
out="${1:-benchmarks/results/gpu}"
mkdir -p "$out" "$out/models"
python - <<'PY'
import onnxruntime as ort, sys
provs = ort.get_available_providers()
print("providers:", provs)
if "CUDAExecutionProvider" not in provs:
    sys.exit("onnxruntime has no CUDAExecutionProvider here: pip install onnxruntime-gpu")
PY
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv > "$out/gpu.csv" || true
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
