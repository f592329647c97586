#!/bin/sh
# The measurements of docs/latency.md in one sitting, in its order (run from the repository
# root with nothing else running; about 10 minutes on 2 cores after the build). Each step's
# output goes next to this script. The committed outputs were made in two parts (see
# docs/latency.md, "The sitting"); the extra pinned loop runs (pinned/) by hand:
#   target/release/kprl-bench loop --steps 1000 --latency-ms 10 --rt-priority 50 --cpu K
set -eux
O=docs/latency
cargo build --workspace --release --locked --bins
B=target/release/kprl-bench
uptime > $O/uptime_start.txt
lscpu > $O/lscpu.txt
for i in 1 2 3; do
  $B loop --steps 1000 --latency-ms 10 --rt-priority 50 --json $O/loop$i.json > $O/loop$i.txt 2>&1
done
$B loop --steps 1000 --latency-ms 10 --rt-priority 50 --cpu 1 --json $O/loop_cpu1.json > $O/loop_cpu1.txt 2>&1
$B match --keypoints 256 > $O/match256.txt 2>&1
$B match --keypoints 256 --rule ratio > $O/match256_ratio.txt 2>&1
$B match --keypoints 48 --rule ratio > $O/match48_ratio.txt 2>&1
$B extract models/generated/xfeat.onnx > $O/extract.txt 2>&1
python3 scripts/bench_vs_ort.py > $O/bench_vs_ort.txt 2>&1
cargo bench --bench pipeline > $O/pipeline.txt 2>&1
taskset -c 1 cargo bench -p kprl --bench render > $O/render.txt 2>&1
python3 scripts/int8_activations.py > $O/int8_activations.txt 2>&1
uptime > $O/uptime_end.txt
