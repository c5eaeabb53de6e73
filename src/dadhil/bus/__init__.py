"""Frames on and off a CAN bus: the unixcan interface, bus load, the node shells' plumbing.

:func:`dadhil.bus.shell.open_bus` opens any python-can bus with one error type;
:mod:`dadhil.bus.shell` also holds what every node process needs around its
loop (signals, real-time priority and affinity, dying with its parent).
Imports only :mod:`dadhil.errors`, never a node or an app.
"""
