set -e
. .venv/bin/activate
c=runs/cand_d2n16
for pair in "$c/matrack_edge.onnx MATrack-d2n16" "$c/matrack_edge.int8.onnx MATrack-d2n16-int8" "$c/gates/matrack_edge.int8.onnx MATrack-d2n16-int8gates" "$c/pc/matrack_edge.int8.onnx MATrack-d2n16-int8pc"; do
  set -- $pair
  matrack-rt eval --dataset otb --root ../shared/data/real/dev --results results/r20/dev --restarts 20 --tracker matrack --model $1 --name $2 --workers 1 --quiet
done
matrack-rt report results/r20/dev --dataset otb --root ../shared/data/real/dev --restarts 20 --against MATrack-d2n16
echo done
