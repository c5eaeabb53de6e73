#!/bin/sh
# Guest side of tests/vm/test_socketcan_vm.py: every SocketCAN check in one VM boot.
#   tools/vm/run-in-vm.sh sh tools/vm/socketcan-check.sh [PYTHON] [DURATION_S]
# Runs inside the VM (vcan0 up, cwd = the checkout); results go to $VM_OUT:
#   candump.log        candump -L vcan0 over the whole script (independent peer)
#   peer.json          tools/vm/peer_check.py: cansend -> python-can socketcan -> codec
#   emulator.log/.json python -m firmware_sim -i socketcan -c vcan0 --timing lockstep
#   run.json, run.err  python -m dadhil run -i socketcan -c vcan0 --timing lockstep
#   times              elapsed guest seconds of each step; rc.* exit codes
PY=${1:-.venv/bin/python}
DURATION=${2:-0.5}
OUT=${VM_OUT:?run me through tools/vm/run-in-vm.sh}
t0=$(date +%s.%N)
stamp() { echo "$1 $(echo "$(date +%s.%N) - $t0" | bc 2>/dev/null || date +%s.%N)" >> "$OUT/times"; }

candump -L vcan0 > "$OUT/candump.log" 2> "$OUT/candump.err" &
CANDUMP=$!
sleep 0.2
stamp candump_started

"$PY" tools/vm/peer_check.py "$OUT/peer.json" > "$OUT/peer.out" 2>&1
echo $? > "$OUT/rc.peer"
stamp peer_done

# Emulator first; it warms numba, then logs "lockstep run: ..." and waits for the
# controller's commands (lockstep: the VM's slowness cannot cause misses).
"$PY" -m firmware_sim -i socketcan -c vcan0 --scenario paper --timing lockstep \
    --json "$OUT/emulator.json" > "$OUT/emulator.log" 2>&1 &
EMU=$!
i=0
until grep -q "lockstep run" "$OUT/emulator.log" 2>/dev/null; do
    i=$((i + 1))
    if [ $i -gt 1200 ] || ! kill -0 $EMU 2>/dev/null; then
        echo "emulator not ready" >> "$OUT/emulator.log"
        break
    fi
    sleep 0.1
done
stamp emulator_ready

"$PY" -m dadhil run -i socketcan -c vcan0 --scenario paper --timing lockstep \
    --duration "$DURATION" --quiet --json "$OUT/run.json" > "$OUT/run.out" 2> "$OUT/run.err"
echo $? > "$OUT/rc.run"
stamp run_done

kill -TERM $EMU 2>/dev/null
wait $EMU
echo $? > "$OUT/rc.emulator"
sleep 0.2
kill -INT $CANDUMP 2>/dev/null
wait $CANDUMP
stamp done
exit 0
