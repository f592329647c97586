#!/usr/bin/env bash
# The servo gate of the hand-written policies (`control.servo_min_matches`), chosen on the
# val episodes: `builtin:scan-memory` at each gate, oracle arrival, default matcher (cosine
# 0.82, K = 256). Prints one Markdown row per gate (success rate, SPL) and keeps each run's
# JSON in OUT_DIR. About 3-5 min per gate on one thread; two gates run at a time.
# Usage: scripts/servo_gate.sh [OUT_DIR] [GATES...]   (default /tmp/servo_gate, the gates below)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-/tmp/servo_gate}
shift || true
gates=("$@")
[ ${#gates[@]} -gt 0 ] || gates=(3 25 40 50 60 80 100 130 180 256)
mkdir -p "$out"
cargo build --release --locked --bin kprl-eval >/dev/null
run() {
  printf '[control]\nservo_min_matches = %d\n' "$1" >"$out/gate$1.toml"
  target/release/kprl-eval --episodes models/eval/val_episodes.json --config "$out/gate$1.toml" \
    --algo "gate$1=builtin:scan-memory" --arrival oracle --threads 1 \
    --json "$out/gate$1.json" >"$out/gate$1.md" 2>"$out/gate$1.log"
}
for ((i = 0; i < ${#gates[@]}; i += 2)); do
  run "${gates[i]}" &
  [ $((i + 1)) -lt ${#gates[@]} ] && run "${gates[i + 1]}" &
  wait
done
echo "| control.servo_min_matches | success rate | SPL |"
echo "|---|---|---|"
for g in "${gates[@]}"; do
  sed -n 's/^kprl-eval: gate[0-9]* (oracle): SR \([0-9.]*\) SPL \([0-9.]*\) .*/\1 \2/p' "$out/gate$g.log" |
    awk -v g="$g" '{printf "| %s | %s | %s |\n", g, $1, $2}'
done
