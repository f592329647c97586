#!/bin/sh
# The PBVS baseline's numbers in docs/pbvs/ (run from the repository root; niced so it shares
# the machine). Each step writes its Markdown (stdout), JSON and log next to this script:
#   table1_pbvs.md        Table I: PBVS with the default matcher, oracle and self-stop arrival
#   table1_keypointrl.md  the shipped KeypointRL in the same harness, oracle and self-stop
#   fairness.md           oracle correspondences, goal-depth noise 5 %, 20 % (oracle arrival)
#   pose_error.md         the solver's pose error on rendered pairs
# KPRL_EVAL may point at an already built kprl-eval.
set -eu
D=docs/pbvs
E=${KPRL_EVAL:-}
if [ -z "$E" ]; then
    cargo build --workspace --release --locked --bin kprl-eval
    E=target/release/kprl-eval
fi
nice -n 10 $E --algo PBVS=builtin:pbvs \
    --json $D/table1_pbvs.json > $D/table1_pbvs.md 2> $D/table1_pbvs.log
nice -n 10 $E --algo KeypointRL=keypointrl \
    --json $D/table1_keypointrl.json > $D/table1_keypointrl.md 2> $D/table1_keypointrl.log
nice -n 10 $E --arrival oracle \
    --algo "PBVS oracle correspondences=builtin:pbvs:corr=oracle" \
    --algo "PBVS goal depth noise 5 %=builtin:pbvs:depth_noise=0.05" \
    --algo "PBVS goal depth noise 20 %=builtin:pbvs:depth_noise=0.2" \
    --json $D/fairness.json > $D/fairness.md 2> $D/fairness.log
nice -n 10 $E pose-error --json $D/pose_error.json > $D/pose_error.md 2> $D/pose_error.log
