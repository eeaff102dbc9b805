#!/usr/bin/env bash
# `make demo`: one episode of the decentralized swarm with the shipped policy, rendered to a GIF.
# Each agent is its own OS process; they talk over DDS with the two-round DCC protocol.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="$ROOT/.venv/bin"
OUT="${DEMO_OUT:-$ROOT/out/demo}"
POLICY="${DEMO_POLICY:-$ROOT/models/dcc_policy.pt}"
TESTSET="${DEMO_TESTSET:-$ROOT/data/testsets/40length_8agents_0.3density.pth.gz}"
CASE="${DEMO_CASE:-0}"
[ -f "$POLICY" ] || { echo "demo: no policy at $POLICY (train one: see README, 'Training')" >&2; exit 2; }
"$PY/dcc-swarm" --policy "$POLICY" --test-set "$TESTSET" --case "$CASE" --markers --out "$OUT"
"$PY/python" -m dcc_core.render "$OUT/trace.jsonl" --instance "$OUT/instance.npz" --out "$OUT/episode.gif"
echo "demo: summary $OUT/summary.json, animation $OUT/episode.gif"
