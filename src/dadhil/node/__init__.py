"""The controller node: its pure core (:mod:`.supervisor`) and its thin shell (:mod:`.loop`).

The supervisor takes events with explicit times and returns the frames to
send; the loop owns the bus, the clock and the per-cycle records. The node
knows the ground floor (protocol, bus, control, config) and never the emulator.
"""
