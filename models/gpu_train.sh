#!/usr/bin/env bash
# One GPU training stage of the shipped model (issue 9), for a lent CUDA machine; the CPU path never
# needs it. Prepared here, not yet run (no GPU was lent to the session that wrote it).
#   here:        python models/pack_gpu_data.py gpu_data        # < 64 MiB, see the script
#   device call: bash models/gpu_train.sh gpu_data "$OUT"        # carry gpu_data; timeout ~600 s
# Resumes from checkpoints/edge_real.pt (the committed compact checkpoint), trains 8 minutes of wall
# clock on CUDA in bf16 with big batches, writes $OUT/edge_real_gpu/last.pt and a compact copy
# $OUT/edge_real_gpu.pt to commit as the next checkpoints/edge_real.pt after checking it on dev/.
set -euo pipefail
data="${1:-gpu_data}"
out="${2:-${OUT:-runs}}"
minutes="${MINUTES:-8}"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
python -c "import torch, cv2; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.__version__, torch.cuda.get_device_name())"
step=$(python -c "import torch; print(torch.load('checkpoints/edge_real.pt', map_location='cpu', weights_only=True)['step'])")
# the checkpoint's crop rule goes on (search-region floor: a model property, configs/edge_real.toml)
floor=$(python -c "import torch; print(torch.load('checkpoints/edge_real.pt', map_location='cpu', weights_only=True)['config'].get('search_min_side', 0))")
mkdir -p "$out"
cat > "$out/gpu.toml" <<TOML
name = "edge_real_gpu"
model = "edge"
model_overrides = { search_min_side = $floor }
out_dir = "$out/edge_real_gpu"
resume_from = "checkpoints/edge_real.pt"
steps = $((step + 3000))
batch_size = 128
lr = 2e-4
stem_lr_scale = 0.1
warmup_steps = 0
lr_drop_fraction = 0.9
grad_clip = 1.0
bf16 = true
device = "cuda"
num_workers = 12
checkpoint_every = 200
log_every = 50
l1_weight = 5.0
time_budget_minutes = $minutes

[jitter]
color_jitter = 0.2

[[sources]]
kind = "otb"
root = "$data/real_train"
weight = 3.0
options = { max_gap = 50, night_probability = 0.5 }

[[sources]]
kind = "stamps"
root = "$data/extra"
weight = 2.0

[[sources]]
kind = "synthetic"
weight = 1.0

[ntc]
steps = 0
TOML
python -m matrack_rt.train "$out/gpu.toml"
python -m matrack_rt.train --compact "$out/edge_real_gpu/last.pt" "$out/edge_real_gpu.pt"
nvidia-smi --query-gpu=name,memory.used --format=csv > "$out/gpu.csv" || true
