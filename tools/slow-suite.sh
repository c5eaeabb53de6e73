#!/usr/bin/env bash
# The test suite on a slowed host, in N shards side by side: tools/slow-host.sh for each.
#
#   bash tools/slow-suite.sh [--factor F] [--shards N] [PYTEST ARGS...]
#
# tools/slow-host.sh gives its command's processes 1 ms of CPU per F ms (a CFS quota):
# each process runs F times slower, and so does the whole suite, whose processes share
# that one quota: at F = 5 the suite gets a fifth of one core of this 2-core host, ten
# times less CPU than it has, and takes hours. Here each shard (a share of the test
# files, dealt out by size) runs in a slow-host of its own, so every process still runs
# F times slower (what the realtime tests see: each test's nodes share one shard's
# quota as they would share a slow CPU), and N shards finish in about 1/N of the time.
# N * (1 / F) of a core must stay below the host's cores (default 4 shards at F = 5:
# 0.8 of a core). Each shard calibrates the host as its pytest starts and prints
# slow-host's measured slow-down; logs go to out/slow-suite/shardK.log. Exit status:
# the first failing shard's, else 0. Needs what tools/slow-host.sh needs (root for the
# cgroups) and the .venv of tools/test.sh.
set -uo pipefail
cd "$(dirname "$0")/.."
factor=5
shards=4
while [ $# -gt 0 ]; do
    case "$1" in
    --factor) factor=$2; shift 2 ;;
    --shards) shards=$2; shift 2 ;;
    *) break ;;
    esac
done
if [ ! -x .venv/bin/pytest ]; then
    echo "slow-suite: no .venv/bin/pytest: run bash tools/test.sh once" >&2
    exit 2
fi
out=out/slow-suite
mkdir -p "$out"
# The test files, largest first, dealt out in turn (unit tests as one file's worth).
mapfile -t files < <(ls -S tests/integration/test_*.py)
declare -a shard
shard[0]="tests/unit"
for i in "${!files[@]}"; do
    k=$(((i + 1) % shards))
    shard[k]="${shard[k]:-} ${files[i]}"
done
start=$(date +%s)
pids=()
for k in $(seq 0 $((shards - 1))); do
    # shellcheck disable=SC2086  # the file list is words
    bash tools/slow-host.sh --factor "$factor" .venv/bin/pytest -q -p no:cacheprovider \
        "$@" ${shard[k]} >"$out/shard$((k + 1)).log" 2>&1 &
    pids+=($!)
    sleep 5 # each slow-host measures its slow-down before the next one starts
done
status=0
for k in "${!pids[@]}"; do
    wait "${pids[k]}"
    rc=$?
    log="$out/shard$((k + 1)).log"
    echo "shard $((k + 1)): exit $rc; $(head -1 "$log" | sed 's/^slow-host: //')"
    echo "  $(grep -E '^[0-9]+ (passed|failed)|^=+ .*(passed|failed)' "$log" | tail -1)"
    grep '^FAILED' "$log" | sed 's/^/  /'
    if [ "$status" -eq 0 ] && [ "$rc" -ne 0 ]; then
        status=$rc
    fi
done
echo "slow-suite: $shards shards at --factor $factor in $(($(date +%s) - start)) s; logs in $out/"
exit "$status"
