"""What a user runs: the command line, the HIL orchestration, offline simulation and reports.

The only layer that knows both nodes: the controller (:mod:`dadhil.node`) and
the firmware emulator (:mod:`firmware_sim`, started as a process, or its plant
for offline runs).
"""
