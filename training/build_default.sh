#!/usr/bin/env bash
# Rebuild the shipped default model from its committed start and check it, from the repository root with the
# torch extra installed (README set-up). CPU only, about 1 h 15 min on 2 cores.
#   bash training/build_default.sh
# The start (checkpoints/matrack_edge_start.pt) and the teacher (checkpoints/matrack_edge_teacher.pt) come
# from earlier stages of the same line (models/MODEL_CARD.md, "Lineage"); a past stage's files are reachable
# through the commit that shipped it.
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.mmap_threshold=4294967296   # halves the CPU step time (DESIGN.md 5)

# 0. the ImageNet stem and the real-appearance data (once per machine; both checked, refused when wrong)
matrack-rt fetch-weights mobilenet_v2
[ -d data/extra ] || matrack-rt fetch-data data/extra --sequences ../shared/data/real/train

# 1. the last stage: 1,000 steps and the NTC; each run stops cleanly after its time budget and the next resumes
until [ -f runs/matrack_edge/final.pt ]; do python -m matrack_rt.train configs/matrack_edge.toml; done
python -m matrack_rt.train --compact runs/matrack_edge/final.pt runs/matrack_edge.pt

# 2. export with the shipped runtime settings (chosen on validation data by selection/candidate.sh: lost
#    threshold 0.1, lost-target search 1.5:3:10, motion lead 0.5; the paper's NTC band), then every weight
#    MatMul in dynamic int8. From checkpoints/matrack_edge.pt these commands give the shipped files byte for byte
#    (tests/test_packaging.py checks it).
mkdir -p runs/rebuilt
python export/export_onnx.py --checkpoint runs/matrack_edge.pt --out runs/rebuilt --name matrack_edge \
  --lost-threshold 0.1 --lost-search 1.5,3,10 --motion-lead 0.5 --update-band 0.3,0.8
python export/quantize.py runs/rebuilt/matrack_edge.onnx --int8-dynamic
# the same weights with a batch axis, for MultiTracker (its int8 graph 1 and NTC ship; the batch-1 files stay the
# default: they run faster at batch 1)
python export/export_onnx.py --checkpoint runs/matrack_edge.pt --out runs/rebuilt --name matrack_edge_batch --batch dynamic \
  --lost-threshold 0.1 --lost-search 1.5,3,10 --motion-lead 0.5 --update-band 0.3,0.8
python export/quantize.py runs/rebuilt/matrack_edge_batch.onnx --int8-dynamic

# 3. judge it against the shipped files and NanoTrack v2 (selection/README.md), then, if it ships:
#    cp runs/rebuilt/matrack_edge{,.ntc,.int8}.onnx runs/rebuilt/matrack_edge_batch{.ntc,.int8}.onnx models/
#    cp runs/matrack_edge.pt checkpoints/matrack_edge.pt
# 4. engine checks (read by `matrack-rt calibrate --engines`), accuracy and speed for the README
#    python benchmarks/engine_drift.py models/matrack_edge.onnx --engines openvino-f32 --restarts 5
#    bash benchmarks/accuracy.sh
#    python benchmarks/fps.py --peer-nanotrack ../shared/peers/nanotrack_v2 --json benchmarks/results/fps_cpu.json
