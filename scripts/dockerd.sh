#!/usr/bin/env bash
# Makes sure a docker daemon answers for `make images` and `make test`'s container tests, and
# stops only a daemon it started itself:
#
#   bash scripts/dockerd.sh --until-exit-of PID
#
# If `docker info` already answers, nothing happens. Otherwise dockerd is started in the
# background (log: ${TMPDIR:-/tmp}/mcrl-dockerd.log) together with a watcher that stops it once
# process PID (make, from a recipe: $$PPID) has exited, so that the daemon lives exactly as long
# as the make run that needed it. Where dockerd cannot start (not root, no dockerd), it says so
# and exits 0: the container tests then skip with that reason.
set -euo pipefail

UNTIL=""
while [ $# -gt 0 ]; do
  case "$1" in
    --until-exit-of) UNTIL="$2"; shift 2 ;;
    *) echo "dockerd.sh: unknown argument $1 (see the header of $0)" >&2; exit 2 ;;
  esac
done
[ -n "$UNTIL" ] || { echo "dockerd.sh: --until-exit-of PID is required" >&2; exit 2; }

if docker info >/dev/null 2>&1; then
  exit 0
fi
if ! command -v dockerd >/dev/null || [ "$(id -u)" != 0 ]; then
  echo "dockerd.sh: no docker daemon answers and this user cannot start one; the container tests will skip" >&2
  exit 0
fi

LOG="${TMPDIR:-/tmp}/mcrl-dockerd.log"
# setsid: the daemon must outlive this script and the recipe's shell, not make itself.
setsid dockerd >"$LOG" 2>&1 </dev/null &
DAEMON=$!
for _ in $(seq 1 60); do
  docker info >/dev/null 2>&1 && break
  if ! kill -0 "$DAEMON" 2>/dev/null; then
    echo "dockerd.sh: dockerd exited at start; the container tests will skip. Its log ($LOG):" >&2
    tail -n 20 "$LOG" >&2
    exit 0
  fi
  sleep 0.5
done
echo "dockerd.sh: started dockerd (pid $DAEMON, log $LOG); it stops when process $UNTIL exits" >&2
setsid bash -c "while kill -0 $UNTIL 2>/dev/null; do sleep 2; done; kill $DAEMON; \
  for _ in \$(seq 1 60); do kill -0 $DAEMON 2>/dev/null || exit 0; sleep 0.5; done; kill -9 $DAEMON" \
  >/dev/null 2>&1 </dev/null &
