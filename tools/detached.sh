#!/usr/bin/env bash
# Runs a long job detached from the shell that started it, so that it outlives a terminal or a
# remote command with a time limit; then waits for it a bounded time.
#
#   bash tools/detached.sh launch DIR -- python -m memonav_jax.train --config ... --run-dir RUN
#   bash tools/detached.sh wait DIR SECONDS      # until the job ends or SECONDS pass; prints the log's tail
#   bash tools/detached.sh status DIR            # running | exited RC | none
#
# DIR holds the job's files: log (stdout + stderr), pid, and rc once it has ended.
# `wait` exits 0 when the job ended with status 0, the job's status when it failed, and 3 when it
# is still running after SECONDS.
set -euo pipefail

usage() { sed -n '2,12p' "$0" >&2; exit 2; }
[ $# -ge 2 ] || usage
cmd=$1 dir=$2
shift 2

state() {
  if [ -f "$dir/rc" ]; then echo "exited $(cat "$dir/rc")"
  elif [ -f "$dir/pid" ] && kill -0 "$(cat "$dir/pid")" 2>/dev/null; then echo running
  else echo none; fi
}

case $cmd in
  launch)
    [ "${1:-}" = "--" ] || usage
    shift
    [ $# -ge 1 ] || usage
    if [ "$(state)" = running ]; then echo "a job is already running in $dir (pid $(cat "$dir/pid"))" >&2; exit 2; fi
    mkdir -p "$dir"
    rm -f "$dir/rc"
    setsid nohup bash -c '"$@" > "$0/log" 2>&1; echo $? > "$0/rc"' "$dir" "$@" < /dev/null > /dev/null 2>&1 &
    echo $! > "$dir/pid"
    echo "launched pid $(cat "$dir/pid"); log: $dir/log"
    ;;
  wait)
    [ $# -eq 1 ] || usage
    deadline=$(( $(date +%s) + $1 ))
    while [ "$(state)" = running ] && [ "$(date +%s)" -lt "$deadline" ]; do sleep 2; done
    tail -c 6000 "$dir/log" 2>/dev/null | tr '\r' '\n' | tail -n 40 || true
    s=$(state)
    echo "job: $s"
    case $s in
      running) exit 3 ;;
      "exited 0") exit 0 ;;
      exited*) exit "${s#exited }" ;;
      *) exit 2 ;;
    esac
    ;;
  status)
    state
    ;;
  *) usage ;;
esac
