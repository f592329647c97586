#!/usr/bin/env bash
# Bring up a SocketCAN interface for kprl-run's ODrive axes.
#
# Usage: can-up.sh [--dry-run] [IFACE] [BITRATE]
#   IFACE     default can0
#   BITRATE   default 500000; must equal the drives' CAN baud rate (ODrive: odrivetool
#             `odrv0.can.config.baud_rate`, or the ODrive GUI for Pro/S1/Micro)
#   --dry-run print the commands instead of running them
# Environment: RESTART_MS (default 100), TXQUEUELEN (default 1000).
#
# Why these settings (bus pitfalls seen in real systems):
# - restart-ms: after bus-off (a wiring fault, a missing terminator, a drive rebooting) the
#   controller stays off the bus until restarted; restart-ms makes the kernel restart it.
#   kprl-run restarts it sooner itself (link down/up, which also drops what the kernel had
#   queued; needs CAP_NET_ADMIN): restart-ms is the fallback when it cannot.
# - txqueuelen: the default queue of 10 frames overflows (ENOBUFS) in bursts, e.g. start-up
#   or two axes' setpoints plus requests at 50 Hz; kprl-run never busy-retries a full queue.
# - The interface is taken down first: frames queued while the bus was down would go out
#   when it comes back, and only stop/idle frames may follow a fault.
# - berr-reporting (bus-error frames, so errors are visible) is turned on where the driver
#   supports it; some (e.g. gs_usb/candleLight firmware) do not, which is not an error here.
set -euo pipefail

dry=0
if [ "${1:-}" = "--dry-run" ]; then
  dry=1
  shift
fi
iface=${1:-can0}
bitrate=${2:-500000}
restart_ms=${RESTART_MS:-100}
txqueuelen=${TXQUEUELEN:-1000}

for v in "$bitrate" "$restart_ms" "$txqueuelen"; do
  case "$v" in
    ''|*[!0-9]*) echo "can-up: '$v' is not a number (usage: can-up.sh [--dry-run] [IFACE] [BITRATE])" >&2; exit 2 ;;
  esac
done
if [ "$bitrate" -lt 10000 ] || [ "$bitrate" -gt 1000000 ]; then
  echo "can-up: bitrate $bitrate outside 10000..1000000 (classic CAN)" >&2
  exit 2
fi

run() {
  if [ "$dry" = 1 ]; then
    echo "$*"
  else
    "$@"
  fi
}

if [ "$dry" = 0 ] && [ ! -e "/sys/class/net/$iface" ]; then
  echo "can-up: $iface not found. A CAN HAT (MCP2515) needs its overlay in /boot/firmware/config.txt," >&2
  echo "        e.g. dtoverlay=mcp2515-can0,oscillator=16000000,interrupt=25 (then reboot);" >&2
  echo "        a USB adapter (candleLight/gs_usb) appears when plugged in: ip -details link" >&2
  exit 3
fi

run ip link set "$iface" down
run ip link set "$iface" type can bitrate "$bitrate" restart-ms "$restart_ms"
if [ "$dry" = 1 ]; then
  echo "ip link set $iface type can berr-reporting on  # if the driver supports it"
else
  ip link set "$iface" type can berr-reporting on 2>/dev/null \
    || echo "can-up: note: $iface does not support berr-reporting (fine)" >&2
fi
run ip link set "$iface" txqueuelen "$txqueuelen"
run ip link set "$iface" up
if [ "$dry" = 0 ]; then
  ip -details -statistics link show "$iface"
fi
