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
# pseudo-labelled real video for the narrow stages from session 11 on (NanoTrack v2 as teacher,
# forward-backward checked; configs/edge_d3n.toml reads data/pseudo)
[ -d data/pseudo ] || matrack-rt pseudo-label data/pseudo --video data/extra/videos/vtest.avi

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
# 1c. the narrow 3-block model (sessions 7-11, shipped from session 11): every block's MLP pruned 768 -> 384
#     and the head's branches to 48-32-16-8, keeping the heaviest units, then fine-tuned in stages
#     (configs/edge_d3n.toml resumes from checkpoints/edge_d3n.pt; from the depth-3 final instead, first
#     `python -m matrack_rt.train --compact runs/edge_d3/final.pt checkpoints/edge_d3n.pt --mlp-hidden 384
#     --head-channels 48,32,16,8`, and set `steps` / `lr_drop_fraction` for each stage as the config's
#     comments record them)
until [ -f runs/edge_d3n/final.pt ]; do python -m matrack_rt.train configs/edge_d3n.toml; done
# 1d. the 2-block narrow model (session 12, shipped from session 12): stage a of 1c (step 22,900) cut to its
#     first two blocks, fine-tuned in stages (22,900 -> 24,600 -> 27,300 -> 29,800 -> 33,500 -> 37,000 ->
#     40,000 -> 43,000 -> 44,000 -> 45,500 -> 46,123 -> 47,500 -> 48,446 -> 49,350, the config's comments record
#     each; the presence term from 37,700, wide crops from 41,000, twice the target-absent crops from 45,500).
#     checkpoints/edge_d2n.pt is the shipped step-64,500 compact (session 30: ... -> 49,350 (session 21) ->
#     51,000 -> 52,400 (decoy-centred negatives, README deviation 27) -> ... -> 61,100 (session 27) -> 62,800
#     (session 28) -> 64,500; the config's comments record every stage, the judged-and-not-shipped ones too, whose
#     compacts are checkpoints/edge_d2n_sNN*.pt); the config holds the last stage judged from it (session 31's,
#     not shipped: checkpoints/edge_d2n_s31.pt), so running it repeats that stage.
#     For the shipped files as they are, skip this step and set ck=checkpoints/edge_d2n.pt below (the
#     compact holds the retrained NTC); from stage a instead, first `python -m matrack_rt.train --compact
#     runs/edge_d3n/final.pt checkpoints/edge_d2n.pt --depth 2` and set the config's steps as it records
until [ -f runs/edge_d2n/final.pt ]; do python -m matrack_rt.train configs/edge_d2n.toml; done
ck=runs/edge_d2n/final.pt

# 2. export, judged as every stage is (benchmarks/candidate.sh: lost threshold and lost-target search
#    chosen on validation data only - dev/ with 5 restarts, darkened seed 0 and two synthetic validation
#    sets, seeds disjoint from the report set, with dev/ one pass proposing the guarding threshold - both int8
#    recipes, every report set against the committed shipped files and NanoTrack, benchmarks/ship_check.py);
#    the NTC band is the paper's (0.3, 0.8), the search-region floor (48 px) comes with the checkpoint
mkdir -p results
matrack-rt darken data/dev_night --dataset otb --root "$dev" --seed 0
for sd in 1 2; do matrack-rt darken data/dev_night_s$sd --dataset otb --root "$dev" --seed $sd; done
matrack-rt synth data/synth_night_val --sequences 30 --frames 120 --backgrounds mixed --first-seed 1000
matrack-rt synth data/synth_night_val2 --sequences 60 --frames 120 --backgrounds mixed --first-seed 3000
matrack-rt synth data/synth_night_eval --sequences 30 --frames 120 --backgrounds mixed
bash benchmarks/candidate.sh baselines
# sessions 20-21's read: three recipes, session 18's twelve lost-search arms (the report set is the held-out one here)
SHIPPED=MATrack-edge-d3b-int8 RECIPES="int8 int8gates int8pc" DRIFT_SETS=dev_r20,synth \
LOST_THRESHOLDS=0,0.1,0.2,0.3,0.4,0.5 \
LOST_SEARCHES=1:1:0,1.5:3:0,1.5:3:3,1.5:3:10,1.5:3:3:0.3,1.5:3:10:0.3,1.5:3:10:0.3:20,1.5:3:10:0.5,1.5:2:0,1.5:2:3:0.3,1.5:2:10:0.3,1.5:2:10:0.5:20 \
  bash benchmarks/candidate.sh $ck rebuild
mkdir -p runs/prev_shipped && cp models/matrack_edge*.onnx runs/prev_shipped/   # step 5 times it beside the new files
cp runs/cand_rebuild/matrack_edge.onnx runs/cand_rebuild/matrack_edge.ntc.onnx models/
# the int8 graph benchmarks/ship_check.py chose, as candidate.sh recorded it (the AKTG-fp32 recipe first, sessions
# 17-29's files, then every MatMul dynamic int8, session 30's: the first whose drift is within 1; deviation 24)
int8=$(cat results/candidates/chosen_rebuild.txt)
[[ $int8 == *.int8.onnx ]] || { echo "ship_check chose $int8, no int8 graph: see results/candidates/ship_check_rebuild.json"; exit 3; }
cp "$int8" "${int8%.onnx}.ntc.onnx" models/
# engine checks: OpenVINO's AUC against onnxruntime fp32, read by `matrack-rt calibrate --engines`
engines=openvino-f32  # bf16 only where this CPU runs it natively (OpenVINO compiles it as f32 elsewhere)
grep -qwE 'amx_bf16|avx512_bf16' /proc/cpuinfo && engines=openvino-bf16,openvino-f32
python benchmarks/engine_drift.py models/matrack_edge.onnx --engines $engines --restarts 5  # the read of deviation 26
python -m matrack_rt.train --compact $ck checkpoints/edge_d2n.pt

# 2b. session 44's default replaces those files: the 112 px line's stage d2n112sd10 (configs/edge_d2n112sd.toml
#     records its history; compact checkpoints/edge_d2n112sd10_s40.pt, trained on from the step-64,500 weights above
#     in sessions 32-40) judged with the motion lead stored and the every-MatMul int8 recipe
#     (ship_rule_session44.txt rules 47 and 50; runs as runs/judge_s44.sh did, with the session-30 files as SHIPPED)
SHIPPED=MATrack-edge-d3b-int8 RECIPES=int8 DRIFT_SETS=dev_r20,synth HELDOUT=data/synth_night_eval MOTION_LEAD=0.5 \
LOST_THRESHOLDS=0,0.1,0.2,0.3,0.4,0.5 INCUMBENT_THRESHOLD=0.1 INCUMBENT_SEARCH=1.5:3:10 INCUMBENT_MARGIN=1.0 \
LOST_SEARCHES=1:1:0,1.5:3:0,1.5:3:3,1.5:3:10,1.5:3:3:0.3,1.5:3:10:0.3,1.5:3:10:0.3:20,1.5:3:10:0.5,1.5:2:0,1.5:2:3:0.3,1.5:2:10:0.3,1.5:2:10:0.5:20,1.5:3:10:0:0:3,1.5:3:10:0:0:5 \
  bash benchmarks/candidate.sh checkpoints/edge_d2n112sd10_s40.pt d2n112sd10lead
cp runs/cand_d2n112sd10lead/matrack_edge.onnx runs/cand_d2n112sd10lead/matrack_edge.ntc.onnx \
   runs/cand_d2n112sd10lead/matrack_edge.int8.onnx runs/cand_d2n112sd10lead/matrack_edge.int8.ntc.onnx models/
python benchmarks/engine_drift.py models/matrack_edge.onnx --engines $engines --restarts 5  # session 44: openvino-f32

# 3. one-pass evaluation, every tracker on the same frames: dev/ as it is, dev/ darkened by the
#    low-light model (seed 0, and seeds 1 and 2 to see the noise), the held-out synthetic night set
#    (evaluation seeds, never trained on); the previous model re-exported as in step 5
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

# 5. speed on a quiet machine, side by side in one run with NanoTrack and the files this rebuild
#    replaced (step 2); rows take turns over 8 rounds so that a drifting host slows all of them alike
python benchmarks/fps.py --model models/matrack_edge.onnx --peer-nanotrack ../shared/peers/nanotrack_v2 \
  --baseline-model runs/prev_shipped/matrack_edge.onnx --threads default,0,1,2 --spin on --variants fp32,int8 \
  --backends openvino-bf16 --no-torch --frames 300 --rounds 8 --json benchmarks/results/fps_cpu_session11.json
python benchmarks/soak.py --model models/matrack_edge.onnx --json benchmarks/results/soak_cpu.json
