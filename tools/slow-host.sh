#!/usr/bin/env bash
# Run CMD on a deliberately slowed host:
#   tools/slow-host.sh [--factor F | --host-factor H] CMD...
#
# So that anyone can reproduce, on a fast machine, what a Pi-class host does to the
# realtime nodes and the tests (issue 17): CMD and every process it starts get 1/F of
# one CPU in all,
#   - by a cgroup v2 CPU limit (cpu.max) where the kernel allows it,
#   - else by a cgroup v1 CFS quota (cpu.cfs_quota_us),
#   - else by F-1 competing busy processes per CPU at our priority (a time-sliced
#     slow-down: stalls of a few ms rather than a slower CPU).
# The quota's period is F ms (the kernel's smallest quota is 1 ms), so a node runs at
# most 1 ms at a time before it waits. It prints which it used and the effective
# slow-down, measured with the loop `for i in range(10**7): s += i` (wall time, before
# and under the limit), and the host factor against 0.6 s, that loop on a fast host.
# --factor F slows this host F times (default 4). --host-factor H slows it to H times
# the fast host (a Raspberry Pi 4 is about 6) however fast it is today: F = H / this
# host's factor, and no limit at all when the host is that slow already.
# Needs root for the cgroups (as CI and this sandbox run); SCHED_FIFO is not
# permitted inside the v1 group (its rt_runtime is 0): the nodes say so and run at
# normal priority. Exit status: CMD's.
set -euo pipefail
usage="usage: tools/slow-host.sh [--factor F | --host-factor H] CMD..."
factor=4
target=""
case "${1:-}" in
--factor | --host-factor)
    [ $# -ge 2 ] || { echo "slow-host: $1 needs a number; $usage" >&2; exit 2; }
    if [ "$1" = --factor ]; then factor=$2; else target=$2; fi
    shift 2
    ;;
esac
if [ $# -eq 0 ]; then
    echo "$usage" >&2
    exit 2
fi
in_range() { awk -v f="$1" -v lo="$2" -v hi="$3" 'BEGIN { exit !(f + 0 == f && f >= lo && f <= hi) }'; }
if [ -n "$target" ] && ! in_range "$target" 1 200; then
    echo "slow-host: --host-factor $target: expected a number from 1 to 200" >&2
    exit 2
fi
if ! in_range "$factor" 1 50; then
    echo "slow-host: --factor $factor: expected a number from 1 to 50" >&2
    exit 2
fi
PY=${PYTHON:-python3}
loop_s() {
    "$PY" - <<'EOF'
import time
t = time.perf_counter()
exec("s = 0\nfor i in range(10**7):\n    s += i\n", {})
print(f"{time.perf_counter() - t:.2f}")
EOF
}
run() {
    local status=0
    "$@" || status=$?
    exit $status
}

group=""
spinners=()
cleanup() {
    for pid in "${spinners[@]}"; do kill "$pid" 2>/dev/null || true; done
    if [ -n "$group" ] && [ -d "$group" ]; then
        # Our own shell is in the group: move it out before the group can go.
        echo $$ >"$(dirname "$group")/cgroup.procs" 2>/dev/null || true
        rmdir "$group" 2>/dev/null || true
    fi
}
trap cleanup EXIT

before=$(loop_s)
if [ -n "$target" ]; then
    factor=$(awk -v h="$target" -v b="$before" 'BEGIN { printf "%.3f", h * 0.6 / b }')
    if awk -v f="$factor" 'BEGIN { exit !(f < 1.05) }'; then
        awk -v b="$before" -v h="$target" 'BEGIN {
            printf "slow-host: this host is at factor %.1fx already (10^7-loop %.2f s), not faster than %gx: no limit\n",
                b / 0.6, b, h }' >&2
        run "$@"
    fi
fi
quota_us=1000
period_us=$(awk -v f="$factor" 'BEGIN { printf "%d", f * 1000 }')
v2=/sys/fs/cgroup
v1=/sys/fs/cgroup/cpu
if grep -qw cpu "$v2/cgroup.controllers" 2>/dev/null && [ -w "$v2" ] &&
    { grep -qw cpu "$v2/cgroup.subtree_control" || echo +cpu >"$v2/cgroup.subtree_control"; } 2>/dev/null &&
    mkdir "$v2/dadhil-slow-$$" 2>/dev/null; then
    group="$v2/dadhil-slow-$$"
    echo "$quota_us $period_us" >"$group/cpu.max"
    how="cgroup v2 cpu.max $quota_us/$period_us us"
elif [ -w "$v1/cpu.cfs_quota_us" ] && mkdir "$v1/dadhil-slow-$$" 2>/dev/null; then
    group="$v1/dadhil-slow-$$"
    echo "$period_us" >"$group/cpu.cfs_period_us"
    echo "$quota_us" >"$group/cpu.cfs_quota_us"
    how="cgroup v1 cfs quota $quota_us/$period_us us"
fi
if [ -n "$group" ]; then
    echo $$ >"$group/cgroup.procs"
else
    n=$(awk -v f="$factor" 'BEGIN { n = int(f - 1 + 0.5); print (n < 1 ? 1 : n) }')
    cpus=$(nproc)
    for ((c = 0; c < cpus; c++)); do
        for ((i = 0; i < n; i++)); do
            taskset -c "$c" sh -c 'while :; do :; done' &
            spinners+=($!)
        done
    done
    how="$((n * cpus)) busy processes ($n per CPU, no cgroup CPU limit here)"
fi
after=$(loop_s)
awk -v b="$before" -v a="$after" -v how="$how" 'BEGIN {
    printf "slow-host: %s; 10^7-loop %.2f s -> %.2f s: slow-down %.1fx, host factor %.1fx (0.6 s on a fast host)\n",
        how, b, a, a / b, a / 0.6 }' >&2
run "$@"
