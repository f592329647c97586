#!/bin/sh
# The README's results table: Table I of the shipped models on the 240 test episodes, with the
# simulator's success check and with self-decided arrival, beside the hand-written teacher the
# policy imitated and the classical PBVS baseline, all through the same loop, extractor and
# defaults (no config file). Run from the repository root; writes table1.md (stdout),
# table1.json (per episode) and table1.log next to this script. About 25 minutes on 2 cores.
# KPRL_EVAL may point at an already built kprl-eval.
set -eu
D=docs/results
E=${KPRL_EVAL:-}
if [ -z "$E" ]; then
    cargo build --workspace --release --locked --bin kprl-eval
    E=target/release/kprl-eval
fi
nice -n 10 $E \
    --algo "KeypointRL=keypointrl" \
    --algo "KeypointRL int8=keypointrl-int8" \
    --algo "scan-memory (hand-written teacher)=builtin:scan-memory" \
    --algo "PBVS (classical, needs goal depth)=builtin:pbvs" \
    --json $D/table1.json > $D/table1.md 2> $D/table1.log
