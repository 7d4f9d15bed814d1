set -e
. .venv/bin/activate
c=runs/cand_d2n16/pc
python export/quantize.py $c/matrack_edge.onnx --int8-dynamic --per-channel
common=(--tracker matrack --model $c/matrack_edge.int8.onnx --name MATrack-d2n16-int8pc --workers 2 --quiet)
matrack-rt eval --dataset otb --root ../shared/data/real/dev --results results/fresh/dev --restarts 5 "${common[@]}"
matrack-rt eval --dataset synthetic --root data/synth_night_eval2 --results results/fresh/synth "${common[@]}"
matrack-rt eval --dataset otb --root ../shared/data/real/dev --results results/fresh/dev "${common[@]}"
echo done
