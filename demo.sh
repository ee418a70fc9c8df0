#!/usr/bin/env bash
# The README demo: the whole chain on a simulated capture (nothing outside the clone is needed).
set -euo pipefail
cd "$(dirname "$0")"
export PATH="$PWD/.venv/bin:$PATH"
OUT=${DEMO_OUT:-demo_out}
rm -rf "$OUT"; mkdir -p "$OUT"
SEED=${DEMO_SEED:-7}

step() { printf '\n\033[1m== %s\033[0m\n' "$*"; }

step "1. Simulate a Tele-15 + camera + VZ-2000 capture (preset demo, seed $SEED)"
lead-simulate "$OUT/capture" --preset demo --seed "$SEED"

step "2. Inspect the Tele-15 recording (pcap and LVX)"
lead-inspect "$OUT/capture/lidar/tele15.pcap"
lead-inspect "$OUT/capture/lidar/tele15.lvx" --json > "$OUT/inspect.json"
echo "LVX summary written to $OUT/inspect.json"

step "3. Calibrate: align each VZ-2000 scan to the accumulated Tele-15 sweeps (point-to-plane ICP), refine T_cam_lidar"
# exit 1 means a station was rejected: the demo goes on and shows the verdicts
lead-calibrate "$OUT/capture" || [ $? -eq 1 ]
echo "QA pictures (the TLS over a camera frame, residual histograms): $OUT/capture/qa/"
ls "$OUT/capture/qa/"

step "4. Build the dataset: partial depth, ground truth from the aligned scans, the dataset card"
lead-build-dataset "$OUT/capture" --out "$OUT/dataset" --workers 2
echo "dataset card: $OUT/dataset/card.md (pictures in $OUT/dataset/card/)"
sed -n '1,40p' "$OUT/dataset/card.md"

step "5. Train the LEAD extender, preset tiny (teacher STN, then generator PPG)"
lead-train "$OUT/dataset" --out "$OUT/run" --preset tiny

step "6. Evaluate: the paper's metrics, ablations and baselines, uncertainty (AUSE), panels"
lead-eval "$OUT/run/model.pt" "$OUT/dataset" --out "$OUT/eval"
echo "tables: $OUT/eval/results.md, panels: $OUT/eval/panels/"
