#!/usr/bin/env bash
# The shipped policy's evaluation (models/dcc_policy.md): dcc-eval on the project's test sets, a line per set as
# it finishes, results (.json, .md, .png) under OUT; then OUT/report.md, every map size beside the paper's DCC
# row, and with the default specs the expert and PIBT at 80x80 (scripts/bench_expert.py, OUT/expert_80.md).
#   scripts/eval_policy.sh POLICY OUT [SPEC...]
# SPEC: "MODE AGENTS N" (40x40) or "MODE SIZE AGENTS N": the first N cases of SIZElength_AGENTSagents. Default:
# all 200 cases of every 40x40 set in modes dcc and none (about 27 minutes here, most of it dcc at 64 agents,
# where each failed case runs its whole 256 steps) and of every 80x80 set in mode dcc (several hours on 2 cores).
# WORKERS (default 2) sets dcc-eval's processes.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ $# -ge 2 ] || { echo "usage: scripts/eval_policy.sh POLICY OUT [\"MODE [SIZE] AGENTS N\" ...]" >&2; exit 2; }
POLICY=$1 OUT=$2
shift 2
[ -f "$POLICY" ] || { echo "eval_policy: policy $POLICY does not exist" >&2; exit 2; }
WORKERS=${WORKERS:-2}
SPECS=("$@")
DEFAULTS=$(( ${#SPECS[@]} == 0 ))
if [ "$DEFAULTS" -eq 1 ]; then
  for mode in dcc none; do for agents in 4 8 16 32 64; do SPECS+=("$mode 40 $agents 200"); done; done
  for agents in 4 8 16 32 64 128; do SPECS+=("dcc 80 $agents 200"); done
fi
mkdir -p "$OUT"
for spec in "${SPECS[@]}"; do
  read -r -a fields <<<"$spec"
  case ${#fields[@]} in
    3) mode=${fields[0]} size=40 agents=${fields[1]} cases=${fields[2]} ;;
    4) mode=${fields[0]} size=${fields[1]} agents=${fields[2]} cases=${fields[3]} ;;
    *) echo "eval_policy: spec \"$spec\" is not \"MODE [SIZE] AGENTS N\"" >&2; exit 2 ;;
  esac
  name="${mode}_${size}_${agents}"
  start=$(date +%s)
  "$ROOT/.venv/bin/dcc-eval" --policy "$POLICY" --comm-mode "$mode" \
    --test-set "$ROOT/data/testsets/${size}length_${agents}agents_0.3density.pth.gz" --cases "$cases" \
    --workers "$WORKERS" --no-progress --json "$OUT/$name.json" >"$OUT/$name.log" 2>&1
  echo "$mode ${size}x$size $agents agents, $cases cases, $(( $(date +%s) - start )) s: $(tail -n 1 "$OUT/$name.log")"
done
if [ "$DEFAULTS" -eq 1 ]; then
  "$ROOT/.venv/bin/python" "$ROOT/scripts/bench_expert.py" --map-size 80 --agents 4 8 16 32 64 128 --cases 200 \
    --workers "$WORKERS" --methods lacam pibt --testsets "$ROOT/data/testsets" >"$OUT/expert_80.md"
fi
"$ROOT/.venv/bin/python" "$ROOT/scripts/eval_report.py" "$OUT" | tee "$OUT/report.md"
