#!/usr/bin/env bash
# Footprint of kprl-run: binary size (as built and stripped) and peak resident memory during a
# simulator run, for the x86-64 build and, when present, the aarch64 build under qemu.
#
# Usage: scripts/footprint.sh [EXTRA kprl-run ARGS...]
#   default run: --backend sim --episodes 2 --seed 0 --sim-clock
# Needs GNU time (/usr/bin/time; apt-get install time); qemu-aarch64 for the aarch64 row.
# Peak RSS under qemu-user is the emulator's (guest memory plus qemu's own, ~10-20 MiB of
# code cache and tables), so it over-states what the binary needs on a real ARM board.
set -euo pipefail
cd "$(dirname "$0")/.."

x86=${KPRL_X86_BIN:-target/release/kprl-run}
arm=${KPRL_AARCH64_BIN:-}
if [ -z "$arm" ]; then
  for p in dist/aarch64/kprl-run.debug target/aarch64-unknown-linux-gnu/release/kprl-run \
           target-aarch64/aarch64-unknown-linux-gnu/release/kprl-run; do
    if [ -e "$p" ]; then arm=$p; break; fi
  done
fi
if [ ! -x /usr/bin/time ]; then
  echo "footprint: /usr/bin/time missing (apt-get install time)" >&2
  exit 3
fi
args=(--backend sim --episodes 2 --seed 0 --sim-clock)
if [ $# -gt 0 ]; then args=("$@"); fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

mib() { awk -v b="$1" 'BEGIN { printf "%.1f MiB", b / 1048576 }'; }

row() { # name binary strip-tool runner...
  local name=$1 bin=$2 strip=$3
  shift 3
  "$strip" -o "$tmp/stripped" "$bin"
  /usr/bin/time -v -o "$tmp/time" "$@" "$bin" "${args[@]}" > "$tmp/out" 2> "$tmp/err" || {
    echo "footprint: $name run failed:" >&2; cat "$tmp/err" >&2; return 1; }
  local rss_kb
  rss_kb=$(awk -F': ' '/Maximum resident set size/ { print $2 }' "$tmp/time")
  printf '| %s | %s | %s | %s |\n' "$name" "$(mib "$(stat -c %s "$bin")")" \
    "$(mib "$(stat -c %s "$tmp/stripped")")" "$(mib $((rss_kb * 1024)))"
}

echo "kprl-run ${args[*]}"
echo
echo "| build | binary | stripped | peak RSS |"
echo "|---|---|---|---|"
if [ -x "$x86" ]; then
  row "x86-64 ($x86)" "$x86" strip
else
  echo "| x86-64 | not built (cargo build --release --bin kprl-run) | | |"
fi
if [ -n "$arm" ] && command -v qemu-aarch64 >/dev/null && command -v aarch64-linux-gnu-strip >/dev/null; then
  row "aarch64 under qemu ($arm)" "$arm" aarch64-linux-gnu-strip qemu-aarch64 -L /usr/aarch64-linux-gnu
else
  echo "| aarch64 | not measured: needs scripts/build-aarch64.sh, qemu-user and binutils-aarch64-linux-gnu | | |"
fi
