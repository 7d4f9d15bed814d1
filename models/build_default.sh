#!/usr/bin/env bash
# Rebuild the shipped default model and every figure of models/MODEL_CARD.md.
# Run from the repository root with the torch extra installed (README set-up). CPU only; the GPU
# stage (models/gpu_train.sh) is optional.
set -euo pipefail
export GLIBC_TUNABLES=glibc.malloc.mmap_threshold=4294967296   # halves the CPU step time (DESIGN.md 5)
dev=../shared/data/real/dev

# 0. pretrained stem and real-appearance data (once per machine; both checked / refused when wrong)
matrack-rt fetch-weights mobilenet_v2
[ -d data/extra ] || matrack-rt fetch-data data/extra --sequences ../shared/data/real/train

# 1. train in stages: each invocation stops cleanly after `time_budget_minutes` and the next one
#    resumes (runs/edge_real/last.pt, or on a fresh machine the committed checkpoints/edge_real.pt;
#    set resume_from = "" to train from ImageNet weights alone, as the first stage did)
until [ -f runs/edge_real/final.pt ]; do python -m matrack_rt.train configs/edge_real.toml; done
python -m matrack_rt.train --compact runs/edge_real/final.pt checkpoints/edge_real.pt
# 1b. the shipped model has 3 O-ViT blocks (session 6): the first 3 of the depth-4 final, fine-tuned
#     (configs/edge_d3.toml resumes from checkpoints/edge_d3.pt; on a fresh start from ImageNet weights,
#     write it first with `python -m matrack_rt.train --compact runs/edge_real/final.pt
#     checkpoints/edge_d3.pt --depth 3` and lower `steps` to that step + 1,500)
until [ -f runs/edge_d3/final.pt ]; do python -m matrack_rt.train configs/edge_d3.toml; done
ck=runs/edge_d3/final.pt

# 2. export; the lost threshold is chosen on dev/ (the validation set: never trained on), then the
#    int8 variant and the compact resumable checkpoint
mkdir -p results
python export/export_onnx.py --checkpoint $ck --out runs/edge_d3/onnx --name matrack_edge
thr=$(python benchmarks/ntc_ablation.py runs/edge_d3/onnx/matrack_edge.onnx --dataset otb --root "$dev" \
      --lost-thresholds 0,0.1,0.2,0.3 --json results/ntc_sweep_dev.json | tail -1 \
      | python -c "import json, sys; print(json.load(sys.stdin)['lost_threshold'])")
# the NTC band: the paper's (0.3, 0.8); [0.5, 1] replaced the template on nearly every check (step 4);
# the search-region floor (48 px) comes with the checkpoint's configuration
# the lost-target search (session 6): arms swept on validation data only, dev/ with 5 restarts, darkened
# seed 0 and a synthetic validation set (seeds disjoint from the report set); the best mean whose
# restarts figure is within 1 point of holding still was 1.5,3,10 for the shipped weights
# (benchmarks/results/lost_search/depth3_stage2.json, on the int8 graph; the sweeps below run the fp32 one)
matrack-rt darken data/dev_night --dataset otb --root "$dev" --seed 0
matrack-rt synth data/synth_night_val --sequences 30 --frames 120 --backgrounds mixed --first-seed 1000
for set in "otb $dev --restarts 5" "uavdark135 data/dev_night" "synthetic data/synth_night_val"; do
  set -- $set
  python benchmarks/ntc_ablation.py runs/edge_d3/onnx/matrack_edge.onnx --dataset $1 --root $2 "${@:3}" \
    --lost-thresholds "$thr" --lost-searches 1:1:0,1.5:3:0,1.5:3:3,1.5:3:10 --json results/lost_search_$1.json
done
python export/export_onnx.py --checkpoint $ck --out models --name matrack_edge --lost-threshold "$thr" \
  --update-band 0.3,0.8 --lost-search 1.5,3,10
python export/quantize.py models/matrack_edge.onnx --int8-dynamic
python export/quantize.py models/matrack_edge.onnx --int8-static --calib-dataset otb --calib-root ../shared/data/real/train
python export/quantize.py models/matrack_edge.onnx --int8-hybrid --calib-dataset otb --calib-root ../shared/data/real/train
# the int8 recipe with the head's convolutions in static int8 (session 7: faster graph 1, but 2.5 AUC points
# below fp32 on dev/, so not the shipped .int8), written to models/head/ for the comparison of step 5
mkdir -p models/head && cp models/matrack_edge.onnx models/matrack_edge.ntc.onnx models/head/
python export/quantize.py models/head/matrack_edge.onnx --int8-dynamic --static-convs head \
  --calib-dataset otb --calib-root ../shared/data/real/train
python -m matrack_rt.train --compact $ck checkpoints/edge_d3.pt

# 3. one-pass evaluation, every tracker on the same frames: dev/ as it is, dev/ darkened by the
#    low-light model (seed 0, and seeds 1 and 2 to see the noise), the held-out synthetic night set
#    (evaluation seeds, never trained on); the previous model re-exported as in step 5
for sd in 1 2; do matrack-rt darken data/dev_night_s$sd --dataset otb --root "$dev" --seed $sd; done
matrack-rt synth data/synth_night_eval --sequences 30 --frames 120 --backgrounds mixed
python export/export_onnx.py --checkpoint checkpoints/edge_synth.pt --out runs/prev_model --name matrack_edge --lost-threshold 0.1
python export/quantize.py runs/prev_model/matrack_edge.onnx --int8-dynamic
for spec in "matrack models/matrack_edge.onnx MATrack-edge" "matrack models/matrack_edge.int8.onnx MATrack-edge-int8" \
            "matrack runs/prev_model/matrack_edge.int8.onnx MATrack-edge-prev-int8" \
            "nano ../shared/peers/nanotrack_v2 NanoTrackV2" "static - FirstBox"; do
  set -- $spec
  model=(); [ "$2" != "-" ] && model=(--model "$2")
  matrack-rt eval --dataset otb --root "$dev" --tracker "$1" "${model[@]}" --name "$3" --results results/dev --quiet
  matrack-rt eval --dataset otb --root "$dev" --tracker "$1" "${model[@]}" --name "$3" --results results/dev --restarts 5 --quiet
  matrack-rt eval --dataset synthetic --root data/synth_night_eval --tracker "$1" "${model[@]}" --name "$3" --results results/synth --quiet
  for sd in 0 1 2; do
    root=data/dev_night; [ $sd != 0 ] && root=data/dev_night_s$sd
    matrack-rt eval --dataset uavdark135 --root $root --tracker "$1" "${model[@]}" --name "$3" --results results/dev_night_s$sd --quiet
  done
done
matrack-rt report results/dev --dataset otb --root "$dev" --json benchmarks/results/eval/dev.json
matrack-rt report results/dev --dataset otb --root "$dev" --restarts 5 --json benchmarks/results/eval/dev_restarts5.json
matrack-rt report results/synth --dataset synthetic --root data/synth_night_eval --json benchmarks/results/eval/synth.json --per-sequence
matrack-rt report results/dev_night_s0 --dataset uavdark135 --root data/dev_night --json benchmarks/results/eval/dev_night.json
for sd in 1 2; do
  matrack-rt report results/dev_night_s$sd --dataset uavdark135 --root data/dev_night_s$sd --json benchmarks/results/eval/dev_night_seed$sd.json
done

# 4. does the NTC earn its place: the shipped band, updates off, other bands, same frames
for v in "" .int8; do
  python benchmarks/ntc_ablation.py models/matrack_edge$v.onnx --dataset otb --root "$dev" --bands 0.5:1,0.8:1,0.95:1 \
    --json benchmarks/results/ntc_dev${v/./_}.json
  python benchmarks/ntc_ablation.py models/matrack_edge$v.onnx --dataset uavdark135 --root data/dev_night --bands 0.5:1,0.8:1,0.95:1 \
    --json benchmarks/results/ntc_dev_night${v/./_}.json
done

# 5. speed on a quiet machine, side by side in one run with NanoTrack and the previous shipped model
#    (edge_patch, from scratch, commit 07808ca: its files are graph format 1, so its committed compact
#    checkpoint was exported again with today's exporter in step 3, lost threshold 0.1 as it shipped);
#    rows take turns over 10 rounds so that a drifting host slows all of them alike
#    (session 5 also ran int8h, OpenVINO f32, OpenCV DNN and the configs table: fps_cpu_session5.json)
python benchmarks/fps.py --model models/matrack_edge.onnx --peer-nanotrack ../shared/peers/nanotrack_v2 \
  --baseline-model runs/prev_model/matrack_edge.onnx --threads default,1,2 --spin on,off --variants fp32,int8 \
  --backends openvino-bf16 --profile --frames 500 --rounds 10 --json benchmarks/results/fps_cpu_session7.json \
  --raw-graphs "session7-int8-static-head=models/head/matrack_edge.int8.onnx"
python benchmarks/soak.py --model models/matrack_edge.onnx --json benchmarks/results/soak_cpu.json
# measured and not shipped: .int8s slower; .int8h no faster end to end and 1-7 AUC points below fp32
rm -f models/matrack_edge.int8s.onnx models/matrack_edge.int8s.ntc.onnx models/matrack_edge.int8h.onnx models/matrack_edge.int8h.ntc.onnx
rm -rf models/head
