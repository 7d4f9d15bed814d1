#!/usr/bin/env bash
# One GPU training stage of the shipped model, for a CUDA machine; the CPU recipe never needs it. Tested on
# the CPU only (the TOML it writes parses and builds the checkpoint's architecture); not yet run on a GPU.
#   here:        python training/pack_gpu_data.py gpu_data        # < 64 MiB, see the script
#   GPU machine: bash training/gpu_train.sh gpu_data "$OUT"        # carry gpu_data; about 10 minutes
# Resumes from $CKPT (default checkpoints/matrack_edge.pt, the compact checkpoint of the shipped model), with
# that checkpoint's architecture and crop
# rule (every config field that differs from the "edge" preset: depth, MLP width, head, search size, factor and
# floor, template attention), trains 8 minutes of wall clock on CUDA in bf16 with big batches,
# writes $OUT/gpu_stage/last.pt and a compact copy $OUT/gpu_stage.pt to commit as the next $CKPT after
# checking it on dev/.
set -euo pipefail
data="${1:-gpu_data}"
out="${2:-${OUT:-runs}}"
minutes="${MINUTES:-8}"
ckpt="${CKPT:-checkpoints/matrack_edge.pt}"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
python -c "import torch, cv2; assert torch.cuda.is_available(), 'no CUDA device'; print(torch.__version__, torch.cuda.get_device_name())"
step=$(python -c "import torch; print(torch.load('$ckpt', map_location='cpu', weights_only=True)['step'])")
# the checkpoint's architecture and crop rule go on: every field that differs from the preset, as TOML
# (JSON strings and number lists are TOML too); a fixed list of fields would miss any field added later
overrides=$(python -c "
import json, torch
from matrack_rt.config import CONFIGS
c = torch.load('$ckpt', map_location='cpu', weights_only=True)['config']
preset = CONFIGS['edge'].to_dict()
keep = {k: v for k, v in c.items() if k != 'name' and v is not None and v != preset.get(k)}
print(', '.join(f'{k} = {json.dumps(v)}' for k, v in keep.items()))")
mkdir -p "$out"
cat > "$out/gpu.toml" <<TOML
name = "gpu_stage"
model = "edge"
model_overrides = { $overrides }
out_dir = "$out/gpu_stage"
resume_from = "$ckpt"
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
presence_weight = 1.0
time_budget_minutes = $minutes

[jitter]
color_jitter = 0.2
negative_probability = 0.1
wide_probability = 0.15
wide_max_scale = 3.0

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
weight = 5.0
options = { look_alike_probability = 0.5, look_alike_near = [1.0, 2.5] }

[ntc]
steps = 0
TOML
python -m matrack_rt.train "$out/gpu.toml"
python -m matrack_rt.train --compact "$out/gpu_stage/last.pt" "$out/gpu_stage.pt"
nvidia-smi --query-gpu=name,memory.used --format=csv > "$out/gpu.csv" || true
