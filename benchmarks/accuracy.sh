#!/usr/bin/env bash
# Accuracy of the shipped model against NanoTrack v2, every tracker on the same frames: the figures of the
# README's "Shipped model" table. From the repository root, with the README set-up done:
#   bash benchmarks/accuracy.sh [DEV_ROOT] [PEER_FOLDER]      (about 6 minutes on 2 cores)
# DEV_ROOT: an OTB-layout folder (default ../shared/data/real/dev); PEER_FOLDER: NanoTrack v2's two ONNX
# files (default ../shared/peers/nanotrack_v2). Writes the night sets under data/, result files under
# results/accuracy/ and one JSON per set to benchmarks/results/eval_<set>.json.
set -euo pipefail
dev=${1:-../shared/data/real/dev}
peer=${2:-../shared/peers/nanotrack_v2}
res=results/accuracy
out=benchmarks/results
dark() { [ "$1" = 0 ] && echo data/dev_night || echo data/dev_night_s$1; }  # selection/candidate.sh's names
for sd in 0 1 2; do  # three seeds of the low-light model: one seed alone reads several points apart
  [ -d "$(dark $sd)" ] || matrack-rt darken "$(dark $sd)" --dataset otb --root "$dev" --seed $sd
done
# held-out synthetic night scenes (evaluation seeds, never trained on)
[ -d data/synth_night_eval ] || matrack-rt synth data/synth_night_eval --sequences 30 --frames 120 --backgrounds mixed
trackers=("matrack models/matrack_edge.int8.onnx MATrack-edge-int8" "matrack models/matrack_edge.onnx MATrack-edge"
          "nano $peer NanoTrackV2")
for spec in "${trackers[@]}"; do
  set -- $spec
  common=(--tracker "$1" --model "$2" --name "$3" --workers 2 --quiet)
  matrack-rt eval --dataset otb --root "$dev" "${common[@]}" --results $res/dev
  matrack-rt eval --dataset otb --root "$dev" "${common[@]}" --results $res/dev_r5 --restarts 5
  for sd in 0 1 2; do
    matrack-rt eval --dataset uavdark135 --root "$(dark $sd)" "${common[@]}" --results $res/dev_night_s$sd
  done
  matrack-rt eval --dataset synthetic --root data/synth_night_eval "${common[@]}" --results $res/synth
done
pair=(--against NanoTrackV2 --per-sequence)
matrack-rt report $res/dev --dataset otb --root "$dev" "${pair[@]}" --json $out/eval_dev.json
matrack-rt report $res/dev_r5 --dataset otb --root "$dev" --restarts 5 "${pair[@]}" --json $out/eval_dev_restarts5.json
for sd in 0 1 2; do
  matrack-rt report $res/dev_night_s$sd --dataset uavdark135 --root "$(dark $sd)" "${pair[@]}" \
    --json $out/eval_dev_night_seed$sd.json
done
matrack-rt report $res/synth --dataset synthetic --root data/synth_night_eval "${pair[@]}" --json $out/eval_synth_night.json
