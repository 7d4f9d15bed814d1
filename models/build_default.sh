#!/usr/bin/env bash
# Rebuild the shipped default model and every figure of models/MODEL_CARD.md.
# Run from the repository root with the torch extra installed (README set-up). CPU only.
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.mmap_threshold=4294967296   # halves the CPU step time (DESIGN.md 5)

# 1. train (resumes from runs/edge_synth/last.pt when interrupted)
python -m matrack_rt.train configs/edge_synth.toml

# 2. choose the lost threshold on validation seeds (disjoint from the test set), export both graphs
#    with it, then the int8 variant and the compact resumable checkpoint
matrack-rt synth data/synth_night_val --sequences 10 --frames 120 --backgrounds mixed --first-seed 5000
python export/export_onnx.py --checkpoint runs/edge_synth/final.pt --out runs/edge_synth/onnx --name matrack_edge
thr=$(python benchmarks/lost_threshold_sweep.py runs/edge_synth/onnx/matrack_edge.onnx data/synth_night_val \
      | python -c "import json, sys; print(json.load(sys.stdin)['best_lost_threshold'])")
python export/export_onnx.py --checkpoint runs/edge_synth/final.pt --out models --name matrack_edge --lost-threshold "$thr"
python export/quantize.py models/matrack_edge.onnx --int8-dynamic
python -m matrack_rt.train --compact runs/edge_synth/final.pt checkpoints/edge_synth.pt

# 3. held-out synthetic night set (evaluation seeds, never trained on) and the real Crossing sequence
matrack-rt synth data/synth_night_eval --sequences 30 --frames 120 --backgrounds mixed
matrack-rt darken data/crossing_night --dataset otb --root ../shared/data/Crossing --seed 0
for spec in "matrack models/matrack_edge.onnx MATrack-edge" "matrack models/matrack_edge.int8.onnx MATrack-edge-int8" \
            "nano ../shared/peers/nanotrack_v2 NanoTrackV2" "static - FirstBox"; do
  set -- $spec
  model=(); [ "$2" != "-" ] && model=(--model "$2")
  matrack-rt eval --dataset synthetic --root data/synth_night_eval --tracker "$1" "${model[@]}" --name "$3" --results results --workers 2 --quiet
  matrack-rt eval --dataset otb --root ../shared/data/Crossing --tracker "$1" "${model[@]}" --name "$3" --results results --quiet
  matrack-rt eval --dataset uavdark135 --root data/crossing_night --tracker "$1" "${model[@]}" --name "$3" --results results/night --quiet
done
matrack-rt report results --dataset synthetic --root data/synth_night_eval --json results/synthetic.json
matrack-rt report results --dataset otb --root ../shared/data/Crossing --json results/crossing.json
matrack-rt report results/night --dataset uavdark135 --root data/crossing_night --json results/crossing_night.json

# 4. speed, side by side in one run
python benchmarks/fps.py --peer-nanotrack ../shared/peers/nanotrack_v2 --drift-sequences 10 --ablations \
  --configs base,small,tiny,edge --config-frames 30 --json benchmarks/results/fps_cpu.json
