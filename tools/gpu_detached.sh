#!/usr/bin/env bash
# Runs tools/gpu_run.sh as one detached process on a device machine, so that a job longer than one
# device call (10 minutes) trains without stopping: no resume, no second compilation.  A process
# that starts its own session (setsid) outlives the call that started it, and the machine stays
# held while calls follow each other within its idle window; each call below waits on the job and
# copies what it has so far into $OUT.
# Usage on the device:
#   OUT=... T_TRAIN=1400 EVAL=1 bash tools/gpu_detached.sh launch WAIT_S   # start it, then wait
#   OUT=... bash tools/gpu_detached.sh wait WAIT_S                        # wait again
# A call returns after WAIT_S seconds, as soon as the job has ended (then it prints "job done"), or
# once a line of the job's timings file holds UNTIL (UNTIL="train rc=": training has ended).
# JOB_CMD replaces the job (the tests use it); by default it is `bash tools/gpu_run.sh start`.
set -u
action=${1:?launch or wait}; wait_s=${2:?seconds to wait}
OUT=${OUT:-/tmp/gpu_out}; JOB_DIR=${JOB_DIR:-/tmp/detached}; POLL_S=${POLL_S:-5}
mkdir -p "$OUT" "$JOB_DIR"
if [ "$action" = launch ]; then
  [ -f "$JOB_DIR/pid" ] && kill -0 "$(cat "$JOB_DIR/pid")" 2>/dev/null && { echo "a job is already running"; exit 3; }
  rm -f "$JOB_DIR/rc"
  # The job writes into its own folder: $OUT is emptied before each device call.
  setsid bash -c "OUT='$JOB_DIR/out' ${JOB_CMD:-bash tools/gpu_run.sh start} > '$JOB_DIR/log.txt' 2>&1; echo \$? > '$JOB_DIR/rc'" \
    < /dev/null > /dev/null 2>&1 &
  echo $! > "$JOB_DIR/pid"
  echo "launched job $(cat "$JOB_DIR/pid")"
elif [ "$action" != wait ]; then
  echo "unknown action '$action': use launch or wait"; exit 2
fi
start=$SECONDS
reached() { [ -n "${UNTIL:-}" ] && grep -qs -- "$UNTIL" "$JOB_DIR"/out/timings_*.txt; }
while [ $((SECONDS - start)) -lt "$wait_s" ] && [ ! -f "$JOB_DIR/rc" ] && ! reached; do sleep "$POLL_S"; done
# The run's files: its metrics so far, its config, and (once done) the job's own outputs.
RUN=${RUN:-/tmp/run10m}
for f in "$RUN/metrics.jsonl" "$RUN/config.yaml"; do [ -f "$f" ] && cp "$f" "$OUT/"; done
for f in "$JOB_DIR"/out/* "$JOB_DIR/log.txt"; do
  [ -f "$f" ] || continue
  case "$f" in  # progress bars make the job's console logs long: only their ends come back
    *.txt) tail -c 6000 "$f" | tr '\r' '\n' | grep -v '^\s*$' | tail -n 20 > "$OUT/tail_$(basename "$f")" ;;
    *) cp "$f" "$OUT/" ;;
  esac
done
if [ -f "$JOB_DIR/rc" ]; then echo "job done rc=$(cat "$JOB_DIR/rc")"; else echo "job still running"; fi
