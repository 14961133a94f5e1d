#!/usr/bin/env bash
# The peak thread count and memory high-water mark of `appliance run` (the unit's TasksMax and
# MemoryHigh/MemoryMax): the daemon for SECONDS on CONFIG, /proc/PID/status every 0.5 s.
#   bench/daemon_threads.sh config/box-10cam.toml 40
set -euo pipefail
cd "$(dirname "$0")/.."
config=$(realpath "$1"); seconds=${2:-40}
.venv/bin/appliance run --config "$config" --quiet --duration "$seconds" 2>/dev/null &
pid=$!
peak=0; hwm=0
while kill -0 "$pid" 2>/dev/null; do
  t=$(awk '/^Threads/{print $2}' "/proc/$pid/status" 2>/dev/null || true)
  h=$(awk '/^VmHWM/{print $2}' "/proc/$pid/status" 2>/dev/null || true)
  [[ -n $t && $t -gt $peak ]] && peak=$t
  [[ -n $h ]] && hwm=$h
  sleep 0.5
done
echo "$1: peak threads $peak, VmHWM $((hwm / 1024)) MB"
