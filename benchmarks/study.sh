#!/usr/bin/env bash
# The covariate-shift study: expert vs behaviour cloning vs world model, closed loop in
# highway-env, with and without steering disturbances, on training and held-out appearance,
# plus a scenario no training drive saw (intersection) and traffic no training drive saw (a
# denser highway, a circuit with a slow car ahead). Writes results JSON + markdown tables.
#
#   benchmarks/study.sh [OUT_DIR]          (default: benchmarks/results/study)
#   WM=runs/x BC=runs/y EXPERT=0 benchmarks/study.sh   other checkpoints; reuse the expert rows
#   MODELS=wm EXPERT=0 benchmarks/study.sh              rerun only the world model's rows
#
# Shipped checkpoints: checkpoints/small-wm, checkpoints/small-bc (see checkpoints/README.md).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-benchmarks/results/study}
WM=${WM:-checkpoints/small-wm}
BC=${BC:-checkpoints/small-bc}
PUSH="30@100:3,-30@200:3"   # 30° left at 10 s, 30° right at 20 s, each 3 frames (300 ms)
TRAFFIC="highway-dense,racetrack-slow"   # wmgen.sim.scenarios.HELD_OUT_TRAFFIC
COMMON="--seeds 3 --episodes 2 --steps 300 --workers 2 --quiet"
W=.venv/bin/wmgen
mkdir -p "$OUT"
start=$(date +%s)
# The expert's drives depend only on the seeds: EXPERT=0 reuses its results from an earlier run.
if [ "${EXPERT:-1}" = 1 ] || [ ! -f "$OUT/expert-traffic.json" ]; then
  $W eval --expert $COMMON --out "$OUT/expert-clean.json" > /dev/null
  $W eval --expert $COMMON --disturb "$PUSH" --out "$OUT/expert-push.json" > /dev/null
  $W eval --expert $COMMON --scenarios intersection --out "$OUT/expert-intersection.json" > /dev/null
  $W eval --expert $COMMON --scenarios "$TRAFFIC" --out "$OUT/expert-traffic.json" > /dev/null
fi
for m in ${MODELS:-bc wm}; do
  ck=$([ $m = wm ] && echo "$WM" || echo "$BC")
  $W eval --checkpoint "$ck" $COMMON --out "$OUT/$m-clean.json" > /dev/null
  $W eval --checkpoint "$ck" $COMMON --disturb "$PUSH" --out "$OUT/$m-push.json" > /dev/null
  $W eval --checkpoint "$ck" $COMMON --appearance heldout --out "$OUT/$m-heldout.json" > /dev/null
  $W eval --checkpoint "$ck" $COMMON --appearance heldout --disturb "$PUSH" --out "$OUT/$m-heldout-push.json" > /dev/null
  $W eval --checkpoint "$ck" $COMMON --scenarios intersection --out "$OUT/$m-intersection.json" > /dev/null
  $W eval --checkpoint "$ck" $COMMON --scenarios "$TRAFFIC" --out "$OUT/$m-traffic.json" > /dev/null
done
{
  echo "## Training appearance, no disturbance"; $W compare "$OUT"/{expert,bc,wm}-clean.json; echo
  echo "## Training appearance, 30° pushes at 10 s (left) and 20 s (right)"; $W compare "$OUT"/{expert,bc,wm}-push.json; echo
  echo "## Held-out appearance (night, dense fog), no disturbance"
  echo "(the expert reads the simulator state, so its row is the training-appearance one)"
  $W compare "$OUT/expert-clean.json" "$OUT/bc-heldout.json" "$OUT/wm-heldout.json"; echo
  echo "## Held-out appearance, with pushes"; $W compare "$OUT/expert-push.json" "$OUT/bc-heldout-push.json" "$OUT/wm-heldout-push.json"; echo
  echo "## Held-out scenario: intersection (no training drive saw one)"; $W compare "$OUT"/{expert,bc,wm}-intersection.json; echo
  echo "## Held-out traffic: a denser highway, a circuit with a slow car ahead"; $W compare "$OUT"/{expert,bc,wm}-traffic.json; echo
  echo "## World model against behaviour cloning, drive by drive"
  echo "Same drives (scenario, seed, appearance) for both; the interval is a 95 % bootstrap over the paired drives."
  for c in clean push heldout heldout-push intersection traffic; do
    echo; echo "### $c"; $W compare --paired "$OUT/bc-$c.json" "$OUT/wm-$c.json" | sed -n '/^| Metric | World model/,$p'
  done
  echo
  echo "Wall time: $(( $(date +%s) - start )) s on $(nproc) CPU cores."
} > "$OUT/tables.md"
cat "$OUT/tables.md"
