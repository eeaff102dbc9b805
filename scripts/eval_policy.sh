#!/usr/bin/env bash
# The shipped policy's evaluation (models/dcc_policy.md): dcc-eval on the project's 40x40 test sets, comm
# modes dcc and none, a line per set as it finishes; results (.json, .md, .png) under OUT.
#   scripts/eval_policy.sh POLICY OUT [CASES...]
# CASES: "MODE AGENTS N" triples, default all 200 cases of every set in both modes (about 27 minutes here,
# most of it dcc at 64 agents, where each failed case runs its whole 256 steps).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ $# -ge 2 ] || { echo "usage: scripts/eval_policy.sh POLICY OUT [\"MODE AGENTS N\" ...]" >&2; exit 2; }
POLICY=$1 OUT=$2
shift 2
[ -f "$POLICY" ] || { echo "eval_policy: policy $POLICY does not exist" >&2; exit 2; }
SPECS=("$@")
if [ ${#SPECS[@]} -eq 0 ]; then
  for mode in dcc none; do for agents in 4 8 16 32 64; do SPECS+=("$mode $agents 200"); done; done
fi
mkdir -p "$OUT"
for spec in "${SPECS[@]}"; do
  read -r mode agents cases <<<"$spec"
  start=$(date +%s)
  "$ROOT/.venv/bin/dcc-eval" --policy "$POLICY" --comm-mode "$mode" \
    --test-set "$ROOT/data/testsets/40length_${agents}agents_0.3density.pth.gz" --cases "$cases" --workers 2 \
    --no-progress --json "$OUT/${mode}_${agents}.json" >"$OUT/${mode}_${agents}.log" 2>&1
  echo "$mode $agents agents, $cases cases, $(( $(date +%s) - start )) s: $(tail -n 1 "$OUT/${mode}_${agents}.log")"
done
