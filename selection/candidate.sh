#!/usr/bin/env bash
# Judge a training checkpoint against the shipped model and NanoTrack v2 on the same frames: export it, choose
# its lost threshold and lost-target search on validation data only (dev/ with 5 restarts, darkened seed 0,
# data/synth_night_val and data/synth_night_val2; dev/ one pass proposes the threshold that guards the choice),
# write the int8 recipes, track every report set, print one table per set with the paired difference to the
# shipped int8 file, then apply selection/ship_check.py (the int8 drift read on DRIFT_SETS, default dev/ with 20
# restarts and the synthetic set).
#
#   bash selection/candidate.sh baselines [RESULTS]      # the shipped fp32 + int8 files and NanoTrack (once)
#   bash selection/candidate.sh CKPT NAME [RESULTS]      # files in runs/cand_NAME, table in RESULTS/table_NAME.txt
#
# Needs data/dev_night{,_s1,_s2}, data/synth_night_val{,2} and data/synth_night_eval (selection/README.md
# writes them). DARK_SEEDS (default "0 1 2": data/dev_night, data/dev_night_sN) and SYNTH_EVAL (default
# data/synth_night_eval) pick other report sets, e.g. fresh frames for files whose results were seen;
# SHIPPED (default MATrack-shipped-int8) names the shipped int8 file's rows the tables are paired against.
# LOST_THRESHOLDS and LOST_SEARCHES widen or narrow the two validation sweeps; LOST_SEARCHES must hold 1:1:0, the
# arm the choice is bounded by. INCUMBENT_THRESHOLD and INCUMBENT_SEARCH (default: none, the plain best mean) name
# the shipped file's stored settings, kept unless another arm's validation mean beats them by more than
# INCUMBENT_MARGIN (default 1.0: an arg max over arms closer than one run's replicate noise picks noise); the
# incumbent search must be one of LOST_SEARCHES.
# RECIPES (default "int8 int8gates") names the int8 recipes written and tracked: int8 (every MatMul dynamic),
# int8gates (the AKTG's MatMuls fp32), int8pc (every MatMul dynamic, one weight scale per output column).
# HELDOUT (default: none) names a further synthetic set, e.g. data/synth_night_eval, tracked into RESULTS/heldout
# by every file and read by ship_check.py for the int8 drift alone; the baselines need it too.
# Last, selection/vanish_probe.py runs the shipped-model test's vanish scene (tests/test_packaging.py) and 40
# more on every file and the shipped one, for ship_check.py's criterion (v); VANISH_RULE (default paired: a
# sign test over scenes matched by seed; rate: the pass rates) picks its form.
# WINDOW_POWER (default: none stored = 1, OSTrack's window) stores that Hanning window power in every file the
# judge writes, the sweep's graph included, so the threshold and search are chosen with the window the files
# keep. MOTION_LEAD (default: none stored = 0) stores that motion lead likewise.
# The chosen graph's path (the recipe ship_check.py chose) goes to RESULTS/chosen_NAME.txt.
# With HELDOUT, last, the chosen file, its fp32 file and the shipped int8 file are tracked on HELDOUT with 5
# restarts (RESULTS/heldout_r5_NAME.txt) and selection/hidden_targets.py reads the chosen file on
# data/synth_night_val2 (RESULTS/hidden_targets_NAME.txt), for the notes only.
# Evaluation runs 2 worker processes of 1 onnxruntime thread each: the AUCs are then deterministic,
# whatever else the machine is doing (only the FPS column depends on the load). bash reads a script as it
# runs: copy this file before running it if you may edit it meanwhile.
set -euo pipefail
dev=../shared/data/real/dev
shipped=${SHIPPED:-MATrack-shipped-int8}
seeds=${DARK_SEEDS:-0 1 2} synth=${SYNTH_EVAL:-data/synth_night_eval}
dark() { [ "$1" = 0 ] && echo data/dev_night || echo data/dev_night_s$1; }
heldout=${HELDOUT:-} recipes=${RECIPES:-int8 int8gates}
settings=()  # the runtime settings every exported file stores
[ -z "${WINDOW_POWER:-}" ] || settings=(--window-power "$WINDOW_POWER")
[ -z "${MOTION_LEAD:-}" ] || settings+=(--motion-lead "$MOTION_LEAD")
declare -A recipe_dir=([int8]=. [int8gates]=gates [int8pc]=pc) recipe_flags=([int8]="" [int8gates]=--fp32-gates [int8pc]=--per-channel)
for r in $recipes; do
  [ -n "${recipe_dir[$r]:-}" ] || { echo "candidate.sh: unknown recipe '$r' in RECIPES (expected some of ${!recipe_dir[*]})" >&2; exit 2; }
done
searches=${LOST_SEARCHES:-1:1:0,1.5:3:0,1.5:3:3,1.5:3:10,1.5:3:3:0.3,1.5:3:10:0.3,1:1:0:0.3:10,1.5:3:10:0.3:20,1.5:3:10:0.5,1.5:3:10:0.5:20}
# choose_lost_search.py bounds the choice by the hold-still arm's score: without it the judge would stop after
# the sweeps
[[ ",$searches," == *,1:1:0,* ]] || { echo "candidate.sh: LOST_SEARCHES must include the hold-still arm 1:1:0 (the chooser's baseline), got $searches" >&2; exit 2; }
inc_thr=() inc_search=() margin=(--margin "${INCUMBENT_MARGIN:-1.0}")
if [ -n "${INCUMBENT_THRESHOLD:-}" ]; then  # the sweep's keys read 0.0, 0.1: the same float form
  inc_thr=(--incumbent "$(python -c "print(float('$INCUMBENT_THRESHOLD'))")" "${margin[@]}")
fi
if [ -n "${INCUMBENT_SEARCH:-}" ]; then
  [[ ",$searches," == *,$INCUMBENT_SEARCH,* ]] || { echo "candidate.sh: INCUMBENT_SEARCH $INCUMBENT_SEARCH must be one of LOST_SEARCHES ($searches)" >&2; exit 2; }
  inc_search=(--incumbent "$INCUMBENT_SEARCH" "${margin[@]}")
fi
for d in data/dev_night data/synth_night_val data/synth_night_val2 "$synth" $heldout $(for sd in $seeds; do dark $sd; done); do
  [ -d $d ] || { echo "candidate.sh: $d is missing (see selection/README.md)" >&2; exit 2; }
done

eval_all() {  # TRACKER MODEL NAME RESULTS
  local model=() res=$4
  [ "$2" != "-" ] && model=(--model "$2")
  local common=(--tracker "$1" "${model[@]}" --name "$3" --workers 2 --quiet)
  matrack-rt eval --dataset otb --root $dev --results "$res/dev" "${common[@]}"
  matrack-rt eval --dataset otb --root $dev --results "$res/dev" --restarts 5 "${common[@]}"
  for sd in $seeds; do
    matrack-rt eval --dataset uavdark135 --root "$(dark $sd)" --results "$res/dark_s$sd" "${common[@]}"
  done
  matrack-rt eval --dataset synthetic --root "$synth" --results "$res/synth" "${common[@]}"
  [ -z "$heldout" ] || matrack-rt eval --dataset synthetic --root "$heldout" --results "$res/heldout" "${common[@]}"
}

table() {  # RESULTS NAME: one table per set, its JSON in RESULTS/report_NAME_<set>.json (selection/ship_check.py)
  local res=$1 vs=(--against $shipped) j="$1/report_$2"
  echo "== dev/ OPE"; matrack-rt report "$res/dev" --dataset otb --root $dev "${vs[@]}" --json ${j}_dev.json
  echo "== dev/, 5 restarts"
  matrack-rt report "$res/dev" --dataset otb --root $dev --restarts 5 "${vs[@]}" --json ${j}_dev_r5.json
  for sd in $seeds; do
    echo "== darkened seed $sd"
    matrack-rt report "$res/dark_s$sd" --dataset uavdark135 --root "$(dark $sd)" "${vs[@]}" --json ${j}_dark_s$sd.json
  done
  echo "== synthetic ($synth)"
  matrack-rt report "$res/synth" --dataset synthetic --root "$synth" "${vs[@]}" --json ${j}_synth.json
}

if [ "${1:-}" = baselines ]; then
  RES=${2:-results/candidates}
  eval_all matrack models/matrack_edge.onnx MATrack-shipped "$RES"
  eval_all matrack models/matrack_edge.int8.onnx $shipped "$RES"
  eval_all nano ../shared/peers/nanotrack_v2 NanoTrackV2 "$RES"
  exit 0
fi

ck=${1:?usage: candidate.sh CKPT NAME [RESULTS] | candidate.sh baselines [RESULTS]} name=${2:?NAME}
RES=${3:-results/candidates}
out=runs/cand_$name
[ -f "$ck" ] || { echo "candidate.sh: no checkpoint $ck" >&2; exit 2; }
[ -d "$RES/dev/otb/$shipped" ] || { echo "candidate.sh: run 'candidate.sh baselines $RES' first" >&2; exit 2; }
mkdir -p $out/sweep
python export/export_onnx.py --checkpoint "$ck" --out $out/sweep --name matrack_edge "${settings[@]}"
# the lost threshold: dev/ one pass proposes one, then the four validation sets choose, guarded by dev/ r5
# within 1 of the proposal (the synthetic validation sets preferred a lower threshold than dev/ one pass by 3-5
# points, the darkened one a higher)
dev_thr=$(python benchmarks/ntc_ablation.py $out/sweep/matrack_edge.onnx --dataset otb --root $dev \
      --lost-thresholds 0,0.1,0.2,0.3 --sweep-only --json $out/lost_threshold.json | tail -1 \
      | python -c "import json, sys; print(json.load(sys.stdin)['lost_threshold'])")
sweep_validation() {  # PREFIX NTC_ABLATION_ARGS...: the four validation sets, two at a time, into $out/PREFIX_<set>.json
  local p=$1 g=$out/sweep/matrack_edge.onnx bg; shift
  python benchmarks/ntc_ablation.py $g --dataset otb --root $dev --restarts 5 "$@" --sweep-only --json $out/${p}_devr5.json > /dev/null &
  bg=$!
  python benchmarks/ntc_ablation.py $g --dataset uavdark135 --root data/dev_night "$@" --sweep-only --json $out/${p}_dark0.json > /dev/null
  wait $bg  # its exit status, so that set -e stops on a failed sweep
  python benchmarks/ntc_ablation.py $g --dataset synthetic --root data/synth_night_val2 "$@" --sweep-only --json $out/${p}_synthval2.json > /dev/null &
  bg=$!
  python benchmarks/ntc_ablation.py $g --dataset synthetic --root data/synth_night_val "$@" --sweep-only --json $out/${p}_synthval.json > /dev/null
  wait $bg
}
sets() { echo devr5=$out/$1_devr5.json dark0=$out/$1_dark0.json synthval=$out/$1_synthval.json synthval2=$out/$1_synthval2.json; }
sweep_validation lt --lost-thresholds ${LOST_THRESHOLDS:-0,0.1,0.2,0.3,0.4,0.5}
thr=$(python selection/choose_lost_search.py $(sets lt) --sweep lost_threshold \
      --baseline "$(python -c "print(float('$dev_thr'))")" "${inc_thr[@]}" --table $out/lost_threshold.txt)  # sweep keys read 0.0, 0.1
sweep_validation ls --lost-thresholds $thr --lost-searches $searches
search=$(python selection/choose_lost_search.py $(sets ls) "${inc_search[@]}" --table $out/lost_search.txt)  # its table on stderr: the log
echo "lost threshold $thr, lost search $search"
python export/export_onnx.py --checkpoint "$ck" --out $out --name matrack_edge --lost-threshold $thr \
  --update-band 0.3,0.8 --lost-search ${search//:/,} "${settings[@]}"
# each recipe in its own folder beside a copy of the fp32 pair (quantize.py writes next to its input)
files=(MATrack-$name) paths=($out/matrack_edge.onnx)
for r in $recipes; do
  d=$out/${recipe_dir[$r]}  # int8: $out itself
  [ "${recipe_dir[$r]}" = . ] || { mkdir -p $d && cp $out/matrack_edge.onnx $out/matrack_edge.ntc.onnx $d/; }
  python export/quantize.py $d/matrack_edge.onnx --int8-dynamic ${recipe_flags[$r]}
  files+=(MATrack-$name-$r) paths+=($d/matrack_edge.int8.onnx)
done
for i in "${!files[@]}"; do eval_all matrack ${paths[$i]} ${files[$i]} "$RES"; done
table "$RES" $name | tee "$RES/table_$name.txt"
drift_sets=${DRIFT_SETS:-dev_r20,synth}
if [ -n "$heldout" ]; then  # every file against the shipped int8 file; ship_check.py reads the drift alone
  echo "== held-out synthetic ($heldout; drift only)" | tee -a "$RES/table_$name.txt"
  matrack-rt report "$RES/heldout" --dataset synthetic --root "$heldout" --against $shipped \
    --json "$RES/report_${name}_heldout.json" | tee -a "$RES/table_$name.txt"
  drift_sets=$drift_sets,heldout
fi
if [[ ",$drift_sets," == *,dev_r20,* ]]; then  # the candidate's own files only: its int8 drift from its fp32
  for i in "${!files[@]}"; do
    set -- ${paths[$i]} ${files[$i]}
    matrack-rt eval --dataset otb --root $dev --results "$RES/dev" --restarts 20 --tracker matrack --model $1 \
      --name $2 --workers 2 --quiet
  done
  echo "== dev/, 20 restarts (drift only)" | tee -a "$RES/table_$name.txt"
  matrack-rt report "$RES/dev" --dataset otb --root $dev --restarts 20 --trackers "${files[@]}" --against ${files[0]} \
    --json "$RES/report_${name}_dev_r20.json" | tee -a "$RES/table_$name.txt"
fi
# criterion (v): the shipped-model test's vanish scene and 40 more, every file and the shipped int8 file
# (models/matrack_edge.int8.onnx, the file the SHIPPED rows were tracked with)
names=$(IFS=,; echo "${files[*]},$shipped")
python selection/vanish_probe.py "${paths[@]}" models/matrack_edge.int8.onnx --scenes 40 --names "$names" \
  --json "$RES/vanish_$name.json" | tee -a "$RES/table_$name.txt" || true  # a failed scene is read by ship_check
python selection/ship_check.py "$RES" --name $name --shipped $shipped --drift-sets "$drift_sets" \
  --vanish "$RES/vanish_$name.json" --vanish-rule "${VANISH_RULE:-paired}" --json "$RES/ship_check_$name.json"
# the graph ship_check.py chose (its recipe's file, graph 2 beside it), for whoever copies it into models/
chosen=$(python -c "import json, sys; print(json.load(open(sys.argv[1]))['recipe'])" "$RES/ship_check_$name.json")
for i in "${!files[@]}"; do [ "${files[$i]}" = "$chosen" ] && chosen_path=${paths[$i]}; done
echo "$chosen_path" > "$RES/chosen_$name.txt"
# the held-out read (see the header)
[ -n "$heldout" ] || exit 0
for spec in "${paths[0]} ${files[0]}" "$chosen_path $chosen" "models/matrack_edge.int8.onnx $shipped"; do
  set -- $spec
  matrack-rt eval --dataset synthetic --root "$heldout" --results "$RES/heldout" --restarts 5 --tracker matrack \
    --model $1 --name $2 --workers 2 --quiet
done
matrack-rt report "$RES/heldout" --dataset synthetic --root "$heldout" --restarts 5 --trackers ${files[0]} $chosen \
  $shipped --against $shipped | tee "$RES/heldout_r5_$name.txt"
python selection/hidden_targets.py data/synth_night_val2 $chosen_path | tail -2 | tee "$RES/hidden_targets_$name.txt"
