#!/usr/bin/env bash
# One ablation of the covariate-shift study: train a variant of a shipped model, drive it
# under the study's five conditions, compare it drive by drive with another row.
#
#   research/ablation.sh train wm|bc NAME [--seed N] [--set KEY=VALUE ...]
#       the shipped command of that mode (checkpoints/README.md) plus the extra flags,
#       2000 steps into runs/ablations/NAME; run it again after a kill and it resumes
#   research/ablation.sh train grid-wm|grid-bc NAME [--seed N] [--set KEY=VALUE ...]
#       the scene-grid recipe: the joint run (small-bev, with its range-scan term, 1500 steps on
#       DATA, the extra flags) into runs/ablations/NAME-joint, then the policy stage on the pushed
#       drives of PUSH_DATA (brake weight 4, the lead readout) into runs/ablations/NAME; evaluate
#       runs/ablations/NAME/step_001500
#   research/ablation.sh eval CHECKPOINT NAME
#       the study's six conditions (clean, push, heldout, heldout-push, intersection, traffic) into
#       research/results/ablations/NAME-<condition>.json; finished conditions are kept;
#       CONDITIONS="clean push traffic" drives only those
#   research/ablation.sh compare BASE NAME
#       paired driving score and recovery, NAME against BASE, per condition; BASE or NAME
#       "wm"/"bc" are the vector study's rows, "grid-wm"/"grid-bc" the shipped grid pair's
#       (benchmarks/results/study-grid), "a+b" pools training seeds (each drive averaged);
#       a condition either row lacks is listed as not evaluated
#
# Example, the RGB x30 pair of the factor table (docs/results.md):
#   DEC="--set decoder_config.spatial_input=true --set decoder_config.skip=true \
#        --set decoder_config.equalized_lr=false --set decoder_config.data_prior=true \
#        --set decoder_config.rgb_weight=30"
#   research/ablation.sh train wm recon-rgb30-wm-seed1 --seed 1 $DEC
#   research/ablation.sh eval runs/ablations/recon-rgb30-wm-seed1/step_002000 recon-rgb30-wm-seed1
#   research/ablation.sh compare recon-rgb30-bc+recon-rgb30-bc-seed1 recon-rgb30-wm+recon-rgb30-wm-seed1
set -euo pipefail
cd "$(dirname "$0")/.."
W=${WMGEN:-.venv/bin/wmgen}
DATA=${DATA:-data/small256}
PUSH_DATA=${PUSH_DATA:-data/small128-push}   # the grid recipe's stage: drives the expert recovers from pushes
RESULTS=research/results/ablations
ALL_CONDITIONS="clean push heldout heldout-push intersection traffic"
CONDITIONS=${CONDITIONS:-$ALL_CONDITIONS}
PUSH="30@100:3,-30@200:3"   # the study's pushes: 30° left at 10 s, right at 20 s, 3 frames each
COMMON="--seeds 3 --episodes 2 --steps 300 --workers ${WORKERS:-2} --quiet"

usage() { sed -n '2,/^set -e/p' "$0" | grep '^#' | sed 's/^# \{0,1\}//'; exit 2; }

# results file of row NAME under CONDITION; "wm" and "bc" are the shipped study's rows
row() {
  local name=$1 c=$2 part out=""
  for part in ${name//+/ }; do
    case $part in
      wm|bc) f=benchmarks/results/study/$part-$c.json ;;
      grid-wm|grid-bc) f=benchmarks/results/study-grid/${part#grid-}-$c.json ;;
      *) f=$RESULTS/$part-$c.json ;;
    esac
    [ -f "$f" ] || { echo "ablation.sh: no results file $f (run: research/ablation.sh eval CHECKPOINT $part)" >&2; return 1; }
    out=${out:+$out+}$f
  done
  echo "$out"
}

for c in $CONDITIONS; do
  case " $ALL_CONDITIONS " in
    *" $c "*) ;;
    *) echo "ablation.sh: CONDITIONS holds '$c'; the conditions are: $ALL_CONDITIONS" >&2; exit 2 ;;
  esac
done

cmd=${1:-}; shift || true
case $cmd in
  train)
    [ $# -ge 2 ] || usage
    mode=$1 name=$2; shift 2
    case $mode in
      wm) flags="--set loss.kl_weight=0.1 --set loss.kl_rep=0.001 --set loss.history_kl_grad=0" ;;
      bc) flags="" ;;
      grid-wm|grid-bc) ;;
      *) echo "ablation.sh: mode must be wm, bc, grid-wm or grid-bc, not '$mode'" >&2; exit 2 ;;
    esac
    [ -d "$DATA" ] || { echo "ablation.sh: no dataset $DATA; collect it with the command in checkpoints/README.md or set DATA=" >&2; exit 1; }
    if [[ $mode == grid-* ]]; then
      m=${mode#grid-} seed=0 prev=""
      for arg in "$@"; do [ "$prev" = --seed ] && seed=$arg; prev=$arg; done
      [ -d "$PUSH_DATA" ] || { echo "ablation.sh: no pushed drives $PUSH_DATA; collect them with the command in checkpoints/README.md or set PUSH_DATA=" >&2; exit 1; }
      joint=runs/ablations/$name-joint out=runs/ablations/$name
      if [ ! -f "$joint/step_001500/config.json" ]; then
        resume=""; compgen -G "$joint/step_*" > /dev/null && resume=--resume
        # shellcheck disable=SC2086
        $W train --data "$DATA" --out "$joint" --preset small-bev --mode "$m" --steps 1500 --seed 0 \
          --checkpoint-every 100 "$@" $resume
      fi
      resume=""; compgen -G "$out/step_*" > /dev/null && resume=--resume
      # shellcheck disable=SC2086
      $W train --data "$PUSH_DATA" --out "$out" --stage policy --init "$joint/step_001500" --mode "$m" \
        --seed "$seed" --set loss.brake_weight=4 --set grid.policy_lead=true $resume
      exit 0
    fi
    out=runs/ablations/$name
    resume=""
    compgen -G "$out/step_*" > /dev/null && resume=--resume
    # shellcheck disable=SC2086
    $W train --data "$DATA" --out "$out" --preset small --mode "$mode" --steps 2000 --seed 0 \
      --checkpoint-every 100 --set policy.use_history=true --set loss.action_weight=10 \
      $flags "$@" $resume
    ;;
  eval)
    [ $# -eq 2 ] || usage
    ck=$1 name=$2
    [ -f "$ck/config.json" ] || { echo "ablation.sh: $ck is not a checkpoint (no config.json)" >&2; exit 1; }
    mkdir -p "$RESULTS"
    for c in $CONDITIONS; do
      f=$RESULTS/$name-$c.json
      [ -f "$f" ] && continue
      case $c in
        clean) extra="" ;;
        push) extra="--disturb $PUSH" ;;
        heldout) extra="--appearance heldout" ;;
        heldout-push) extra="--appearance heldout --disturb $PUSH" ;;
        intersection) extra="--scenarios intersection" ;;
        traffic) extra="--scenarios highway-dense,racetrack-slow" ;;
      esac
      # shellcheck disable=SC2086
      $W eval --checkpoint "$ck" $COMMON $extra --out "$f" > /dev/null
      echo "$f"
    done
    ;;
  compare)
    [ $# -eq 2 ] || usage
    base=$1 name=$2 found=0
    for c in $CONDITIONS; do
      row "$base" "$c" > /dev/null 2>&1 && row "$name" "$c" > /dev/null 2>&1 && found=1
    done
    if [ $found = 0 ]; then   # not one condition in common: say which file is missing
      for c in $CONDITIONS; do row "$base" "$c" > /dev/null && row "$name" "$c" > /dev/null; done
    fi
    trim() { sed 's/^ *//; s/ *$//'; }
    printf '| condition | driving score (%s) | %s | paired difference | recovered after push |\n|---|---|---|---|---|\n' "$base" "$name"
    for c in $CONDITIONS; do
      # a condition one of the rows was not driven under is listed, not compared
      if ! a=$(row "$base" "$c" 2>/dev/null) || ! b=$(row "$name" "$c" 2>/dev/null); then
        echo "| $c | not evaluated | | | |"; continue
      fi
      table=$($W compare --paired "$a" "$b")
      score=$(echo "$table" | grep -m1 '^| Driving score ↑' | awk -F'|' '{print $3"|"$4}' | tr -d ' ' | sed 's/|/ | /')
      diff=$(echo "$table" | grep '^| Driving score |' | tail -1 | awk -F'|' '{print $3}' | trim)
      rec=$(echo "$table" | grep '^| Recovered after push % |' | tail -1 | awk -F'|' '{print $3}' | trim || true)
      echo "| $c | $score | $diff | ${rec:-–} |"
    done
    ;;
  *) usage ;;
esac
