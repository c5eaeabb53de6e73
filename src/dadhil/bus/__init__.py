"""Frames on and off a CAN bus: the unixcan interface, bus load, the node shells' plumbing.

:func:`dadhil.bus.shell.open_bus` opens any python-can bus with one error type;
:mod:`dadhil.bus.shell` also holds what every node process needs around its
loop (signals, real-time priority and affinity, dying with its parent).
:mod:`dadhil.bus.port` is a node's hot path on any bus (frames without
``can.Message``). :mod:`dadhil.bus.mcaplog` writes and reads ``.mcap`` bus logs.
Imports only :mod:`dadhil.errors`, :mod:`dadhil.files` and :mod:`dadhil.protocol`
(the MCAP log decodes with the codec), never the configuration, the control math,
a node or an app (import-linter contracts, docs/design.md §1).
"""
