#!/usr/bin/env bash
# Shielded execution's figures (README "Shielded execution", models/dcc_policy.md): the policy with and without
# CS-PIBT (dcc-eval --shield none|cs-pibt) on the project's test sets, a line per run as it finishes, results
# (.json, .md, .png) under OUT, then OUT/report.md (scripts/shield_report.py: beside PIBT, the expert and the paper).
#   scripts/eval_shield.sh POLICY OUT             all 200 cases of the 40x40 sets, comm modes dcc and none
#   scripts/eval_shield.sh --k-table POLICY OUT   the stall rule's K on the validation sets (data/validation)
# Environment: SIZE (40 or 80), AGENTS (default: 4 8 16 32 64 at 40x40, 4 8 16 32 at 80x80), MODES ("dcc none"),
# SHIELDS ("none cs-pibt"), CASES (200), WORKERS (2), KS (the K table's values, "0 2 4 8 16"; "8top" adds
# --shield-top-priority), K_SETS (the K table's validation sets and cases).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
KTABLE=0
if [ "${1:-}" = --k-table ]; then KTABLE=1; shift; fi
[ $# -eq 2 ] || { echo "usage: scripts/eval_shield.sh [--k-table] POLICY OUT" >&2; exit 2; }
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

if [ "$KTABLE" -eq 1 ]; then
  K_SETS=${K_SETS:-"seed12/40length_64agents:50 seed11/40length_32agents:100"}
  for k in ${KS:-0 2 4 8 16}; do
    extra=()
    [ "${k%top}" != "$k" ] && extra=(--shield-top-priority)
    for entry in $K_SETS; do
      set=${entry%%:*} cases=${entry##*:}
      run "k${k}_$(basename "$set" | sed 's/40length_//')" "$cases" "$ROOT/data/validation/${set}_0.3density.pth.gz" \
        --comm-mode dcc --shield cs-pibt --shield-stall-steps "${k%top}" "${extra[@]}"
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
