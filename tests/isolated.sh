#!/usr/bin/env bash
# Run a command in a session of its own and, when this machine allows it, in its own PID namespace
# (and its own network namespace where `ip` can bring the loopback up), else as it is.
#
# The Ray tests start Ray's daemons and kill real Ray workers, and Ray's clean-up signals whole
# process groups. In a new session and namespace nothing outside can be signalled or have its
# ports taken, and whatever the tests leave behind ends with the namespace's first process.
# Ctrl-C (or a TERM to this script) is passed on to the whole session.
#   tests/isolated.sh .venv/bin/python -m pytest -m ray
set -uo pipefail
[ "$#" -ge 1 ] || { echo "usage: $0 COMMAND [ARG...]" >&2; exit 2; }

# The namespace's first process stays a shell (a PID 1 ignores TERM; the command, its child, does not).
init='"$@"; exit $?'
if unshare --pid --fork --mount-proc --net sh -c 'ip link set lo up' 2>/dev/null; then
    cmd=(unshare --pid --fork --mount-proc --net --kill-child bash -c "ip link set lo up; $init" _ "$@")
elif unshare --pid --fork --mount-proc true 2>/dev/null; then
    cmd=(unshare --pid --fork --mount-proc --kill-child bash -c "$init" _ "$@")
elif unshare --user --map-root-user --pid --fork --mount-proc true 2>/dev/null; then
    cmd=(unshare --user --map-root-user --pid --fork --mount-proc --kill-child bash -c "$init" _ "$@")
else
    echo "$0: no PID namespace on this machine; running in a new session only" >&2
    cmd=("$@")
fi

setsid --wait "${cmd[@]}" &
child=$!
interrupted=0
trap 'interrupted=1; kill -TERM -- "-$child" 2>/dev/null; (sleep 10; kill -KILL -- "-$child" 2>/dev/null) &' INT TERM HUP
while :; do
    wait "$child"
    rc=$?
    kill -0 "$child" 2>/dev/null || break
done
[ "$interrupted" = 0 ] || exit 130
exit "$rc"
