set -e
. .venv/bin/activate
dev=../shared/data/real/dev
for pair in "models/matrack_edge.int8.onnx base" "/tmp/tfloor/matrack_edge.int8.onnx tfloor"; do
  set -- $pair
  matrack-rt eval --dataset synthetic --root data/synth_night_val --results results/tfloor/sv --tracker matrack --model $1 --name $2 --workers 1 --quiet
  matrack-rt eval --dataset synthetic --root data/synth_night_val2 --results results/tfloor/sv2 --tracker matrack --model $1 --name $2 --workers 1 --quiet
done
for pair in "models/matrack_edge.int8.onnx base" "/tmp/tfloor/matrack_edge.int8.onnx tfloor"; do
  set -- $pair
  matrack-rt eval --dataset otb --root $dev --restarts 5 --results results/tfloor/dev --tracker matrack --model $1 --name $2 --workers 1 --quiet
  matrack-rt eval --dataset uavdark135 --root data/dev_night --results results/tfloor/dark0 --tracker matrack --model $1 --name $2 --workers 1 --quiet
done
echo done
