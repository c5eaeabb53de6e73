#!/bin/sh
# Guest side of tests/vm/test_socketcan_vm.py: every SocketCAN check in one VM boot.
#   tools/vm/run-in-vm.sh sh tools/vm/socketcan-check.sh \
#       [PYTHON] [DURATION_S] [INJECT] [FLOOD_ID] [FLOOD_GAP_MS]
# Runs inside the VM (vcan0 up, cwd = the checkout); results go to $VM_OUT:
#   candump.log        candump -L -d vcan0 over the whole script (independent peer)
#   peer.json          tools/vm/peer_check.py: cansend -> python-can socketcan -> codec
#   emulator.log/.json python -m firmware_sim -i socketcan -c vcan0 --timing lockstep
#   run.json, run.err  python -m dadhil run -i socketcan -c vcan0 --timing lockstep
#   run.mcap           its --record: the frames the controller received and sent
#   rcvlist.txt        the kernel's CAN filter lists (/proc/net/can/rcvlist_fil, _sff)
#                      taken during the controller's run, after the release
#   cangen.err         cangen's messages (the flood; cangen.pid its process)
#   odrive-*           then the same lockstep pair with --profile odrive (ODrive CAN
#                      Simple axes): odrive-candump.log, odrive-emulator.log/.json,
#                      odrive-run.json/.err
#   times              elapsed guest seconds of each step; rc.* exit codes
# Foreign traffic during the lockstep run: from the moment the controller's kernel
# filters are set until its run is over, cangen floods FLOOD_ID (not in the DBC;
# default 555, one frame every FLOOD_GAP_MS ms) and, once the plant is released,
# cansend puts INJECT on the bus once (default: none; the host passes a DRV1_CMD frame
# with a wrong CRC, as cansend's ID#HEX).
PY=${1:-.venv/bin/python}
DURATION=${2:-0.5}
INJECT=${3:-}
FLOOD_ID=${4:-555}
FLOOD_GAP_MS=${5:-2}
OUT=${VM_OUT:?run me through tools/vm/run-in-vm.sh}
t0=$(date +%s.%N)
stamp() {
    echo "$1 $(echo "$(date +%s.%N) - $t0" | bc 2>/dev/null || date +%s.%N)" >> "$OUT/times"
    # the host dates it as it appears (tools/vm/vm.py): a stalled step is named
    echo "vm-step: $1" > /dev/console 2>/dev/null || true
}

# A large receive buffer (root: SO_RCVBUFFORCE): under the flood the slow guest can stall
# candump for longer than the default buffer lasts; -d logs any drop as a DROPCOUNT line.
candump -L -d -r 8388608 vcan0 > "$OUT/candump.log" 2> "$OUT/candump.err" &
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

# Foreign traffic, in the background while the controller runs: the flood from the
# moment the controller's kernel filters are in (an entry for vcan0 in the kernel's list)
# until its run is over; the kernel's lists saved and INJECT sent once the plant is
# released. (A flood that starts before the controller has set its filters fills its
# socket's receive queue while it starts up, and the emulator's first ENC_POS is lost
# in lockstep: the run stalls until the controller's 10 s start timeout.)
(
    until grep -q '^ *vcan0 ' /proc/net/can/rcvlist_fil 2>/dev/null; do sleep 0.02; done
    cangen vcan0 -g "$FLOOD_GAP_MS" -p 10 -I "$FLOOD_ID" -L 8 -D i > "$OUT/cangen.err" 2>&1 &
    echo $! > "$OUT/cangen.pid"
    stamp flood_started
    until grep -q "released: the plant runs" "$OUT/emulator.log" 2>/dev/null; do
        sleep 0.05
    done
    cat /proc/net/can/rcvlist_fil /proc/net/can/rcvlist_sff > "$OUT/rcvlist.txt" 2>&1
    if [ -n "$INJECT" ]; then
        cansend vcan0 "$INJECT"
        echo $? > "$OUT/rc.inject"
    fi
    stamp injected
) &
FOREIGN=$!

"$PY" -m dadhil run -i socketcan -c vcan0 --scenario paper --timing lockstep \
    --duration "$DURATION" --quiet --json "$OUT/run.json" --record "$OUT/run.mcap" \
    > "$OUT/run.out" 2> "$OUT/run.err"
echo $? > "$OUT/rc.run"
stamp run_done
kill $FOREIGN 2>/dev/null
wait $FOREIGN
if [ -s "$OUT/cangen.pid" ]; then
    kill -INT "$(cat "$OUT/cangen.pid")" 2>/dev/null
    i=0
    while kill -0 "$(cat "$OUT/cangen.pid")" 2>/dev/null && [ $i -lt 100 ]; do
        i=$((i + 1))
        sleep 0.1
    done
    stamp flood_stopped
fi
# The flood's end marker (FLOOD_ID, 3 bytes "END"), then wait until candump has logged
# it: candump flushes each line, so by then it has read every flood frame before it.
# (SIGINT drops what is still queued on its socket: on a starved guest candump ran
# seconds behind, and its log lacked the flood's last 1532 frames.) The emulator reads
# the marker too and counts it as ignored, as it counts the flood.
cansend vcan0 "$FLOOD_ID#454E44"
i=0
until grep -q "$FLOOD_ID#454E44" "$OUT/candump.log" 2>/dev/null || [ $i -gt 1200 ]; do
    i=$((i + 1))
    sleep 0.1
done
sleep 0.5
stamp flood_end_logged

kill -TERM $EMU 2>/dev/null
wait $EMU
echo $? > "$OUT/rc.emulator"
sleep 0.2
kill -INT $CANDUMP 2>/dev/null
wait $CANDUMP
stamp native_done

# The ODrive profile on the same vcan0: the emulator plays two CAN Simple axes (nodes 1
# and 2) and the load encoder, the controller arms them the ODrive way; lockstep again.
# Its own candump log, so the native run's checks see the native run alone.
candump -L -d -r 8388608 vcan0 > "$OUT/odrive-candump.log" 2> "$OUT/odrive-candump.err" &
CANDUMP=$!
sleep 0.2
"$PY" -m firmware_sim -i socketcan -c vcan0 --scenario paper --timing lockstep \
    --profile odrive --odrive-nodes 1,2 --release running \
    --json "$OUT/odrive-emulator.json" > "$OUT/odrive-emulator.log" 2>&1 &
EMU=$!
i=0
until grep -q "lockstep run" "$OUT/odrive-emulator.log" 2>/dev/null; do
    i=$((i + 1))
    if [ $i -gt 1200 ] || ! kill -0 $EMU 2>/dev/null; then
        echo "emulator not ready" >> "$OUT/odrive-emulator.log"
        break
    fi
    sleep 0.1
done
stamp odrive_emulator_ready
"$PY" -m dadhil run -i socketcan -c vcan0 --scenario paper --timing lockstep \
    --profile odrive --duration "$DURATION" --quiet --json "$OUT/odrive-run.json" \
    > "$OUT/odrive-run.out" 2> "$OUT/odrive-run.err"
echo $? > "$OUT/rc.odrive-run"
stamp odrive_run_done
kill -TERM $EMU 2>/dev/null
wait $EMU
echo $? > "$OUT/rc.odrive-emulator"
sleep 0.2
kill -INT $CANDUMP 2>/dev/null
wait $CANDUMP
stamp done
exit 0
