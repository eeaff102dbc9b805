#!/usr/bin/env bash
# Shielded execution's figures (README "Shielded execution", models/dcc_policy.md): the policy with and without
# CS-PIBT (dcc-eval --shield none|cs-pibt) on the project's test sets, a line per run as it finishes, results
# (.json, .md, .png) under OUT, then OUT/report.md (scripts/shield_report.py: beside PIBT, the expert and the paper).
#   scripts/eval_shield.sh POLICY OUT             all 200 cases of the 40x40 sets, comm modes dcc and none
#   scripts/eval_shield.sh --k-table POLICY OUT   the stall rule's K on the validation sets (data/validation)
#   scripts/eval_shield.sh --r-table POLICY OUT   the rescue's R (--shield-rescue-after) on the same sets
# Environment: SIZE (40 or 80), AGENTS (default: 4 8 16 32 64 at 40x40, 4 8 16 32 at 80x80), MODES ("dcc none"),
# SHIELDS ("none cs-pibt"), CASES (200), WORKERS (2), KS (the K table's values, "0 2 4 8 16"; "8top" adds
# --shield-top-priority), RS (the R table's values, "0 12 24 48"), K_SETS (both tables' validation sets and cases).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
TABLE=
case "${1:-}" in --k-table | --r-table) TABLE=${1#--}; shift ;; esac
[ $# -eq 2 ] || { echo "usage: scripts/eval_shield.sh [--k-table|--r-table] POLICY OUT" >&2; exit 2; }
POLICY=$1 OUT=$2
[ -f "$POLICY" ] || { echo "eval_shield: policy $POLICY does not exist" >&2; exit 2; }
WORKERS=${WORKERS:-2}
mkdir -p "$OUT"

run() {  # NAME CASES TEST_SET dcc-eval-args...
  local name=$1 cases=$2 set=$3 start
  shift 3
  start=$(date +%s)
  "$ROOT/.venv/bin/dcc-eval" --policy "$POLICY" --test-set "$set" --cases "$cases" --workers "$WORKERS" \
    --no-progress --json "$OUT/$name.json" "$@" >"$OUT/$name.log" 2>&1
  echo "$name, $cases cases, $(( $(date +%s) - start )) s: $(tail -n 1 "$OUT/$name.log")"
}

K_SETS=${K_SETS:-"seed12/40length_64agents:50 seed11/40length_32agents:100"}
if [ "$TABLE" = r-table ]; then
  for r in ${RS:-0 12 24 48}; do
    for entry in $K_SETS; do
      set=${entry%%:*} cases=${entry##*:}
      run "r${r}_$(basename "$set" | sed 's/40length_//')" "$cases" "$ROOT/data/validation/${set}_0.3density.pth.gz" \
        --comm-mode dcc --shield cs-pibt --shield-rescue-after "$r"
    done
  done
elif [ "$TABLE" = k-table ]; then
  for k in ${KS:-0 2 4 8 16}; do
    extra=()
    [ "${k%top}" != "$k" ] && extra=(--shield-top-priority)
    for entry in $K_SETS; do
      set=${entry%%:*} cases=${entry##*:}
      run "k${k}_$(basename "$set" | sed 's/40length_//')" "$cases" "$ROOT/data/validation/${set}_0.3density.pth.gz" \
        --comm-mode dcc --shield cs-pibt --shield-stall-steps "${k%top}" --shield-rescue-after 0 "${extra[@]}"
    done
  done
else
  SIZE=${SIZE:-40}
  if [ "$SIZE" = 40 ]; then AGENTS=${AGENTS:-4 8 16 32 64}; else AGENTS=${AGENTS:-4 8 16 32}; fi
  for mode in ${MODES:-dcc none}; do
    for shield in ${SHIELDS:-none cs-pibt}; do
      for agents in $AGENTS; do
        run "${mode}_${shield}_${SIZE}_${agents}" "${CASES:-200}" \
          "$ROOT/data/testsets/${SIZE}length_${agents}agents_0.3density.pth.gz" --comm-mode "$mode" --shield "$shield"
      done
    done
  done
fi
"$ROOT/.venv/bin/python" "$ROOT/scripts/shield_report.py" "$OUT" | tee "$OUT/report.md"
