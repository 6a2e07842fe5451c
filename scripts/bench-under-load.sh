#!/usr/bin/env bash
# The policy step's and the control tick's tail with the bridge's work beside them: a replay of a
# recorded episode over Zenoh at its 50 Hz (the drivers' stand-in), `flowactor run` (the control
# thread at 50 Hz, the policy thread, commands out) with and without recording its inputs, and with
# and without pinned plan workers. Prints `run`'s own latency lines for each case.
#
#   scripts/bench-under-load.sh <flowactor binary> <robot file> <episode store> <artifact> [seconds] [threads]
#
# The robot file's cameras must match the store's (names and sizes) and the artifact's names.
set -euo pipefail
bin=$1 robot=$2 store=$3 model=$4 seconds=${5:-30} threads=${6:-2}
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
case_run() {
  local name=$1; shift
  # Enough repeats to outlast the run; the replay waits for the bridge's subscriptions.
  "$bin" replay --robot "$robot" --store "$store" --listen "tcp/127.0.0.1:$port" --repeat 1000 \
    --wait-for-subscribers 20 >"$work/replay.log" 2>&1 &
  local replay=$!
  sleep 1
  "$bin" run --robot "$robot" --connect "tcp/127.0.0.1:$port" --model "$model" --instruction transfer_cube \
    --seconds "$seconds" --threads "$threads" "$@" >"$work/run.log" 2>&1 || { cat "$work/run.log"; exit 1; }
  kill "$replay" 2>/dev/null || true
  wait "$replay" 2>/dev/null || true
  echo "== $name"
  grep -E '^(ticks=|policy step:|control tick lateness:|recorded )' "$work/run.log" | sed 's/ images_in_shared_memory=.*//'
  rm -rf "$work/rec.zarr"
}
case_run "replay + run"
case_run "replay + run + recording" --record "$work/rec.zarr"
case_run "replay + run + recording, pinned workers" --record "$work/rec.zarr" --pin-workers
