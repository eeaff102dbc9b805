#!/usr/bin/env bash
# `make demo`: one episode of the decentralized swarm with the shipped policy, then the same instance with
# the RR-N2 baseline in process, both drawn side by side with their request and reply edges.
# Each agent is its own OS process; they talk over DDS with the two-round DCC protocol.
#
# The default case (16 agents on 40x40, case 15 of the project's test set) shows why whom to ask matters: the
# policy solves it in 61 steps with 61 DCC requests; RR-N2 (its two nearest neighbours at every step) takes 78 and 1,455.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="$ROOT/.venv/bin"
OUT="${DEMO_OUT:-$ROOT/out/demo}"
POLICY="${DEMO_POLICY:-$ROOT/models/dcc_policy.pt}"
TESTSET="${DEMO_TESTSET:-$ROOT/data/testsets/40length_16agents_0.3density.pth.gz}"
CASE="${DEMO_CASE:-15}"
[ -f "$POLICY" ] || { echo "demo: no policy at $POLICY (train one: see models/dcc_policy.md)" >&2; exit 2; }
[ -f "$TESTSET" ] || { echo "demo: no test set at $TESTSET" >&2; exit 2; }
MAX_STEPS="${DEMO_MAX_STEPS:-0}"  # 0: the paper's step limit for the map size
rm -rf "$OUT/swarm"
"$PY/dcc-swarm" --policy "$POLICY" --test-set "$TESTSET" --case "$CASE" --max-steps "$MAX_STEPS" \
    --progress bar --out "$OUT/swarm"
"$PY/python" "$ROOT/scripts/demo_report.py" --policy "$POLICY" --run "$OUT/swarm" --out "$OUT" \
    --max-steps "$MAX_STEPS"
