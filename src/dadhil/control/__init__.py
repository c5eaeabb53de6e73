"""Control math: the regulator and observer design, the controllers, the tracking metrics.

Pure: no clock, no bus. Imports the scenario (:mod:`dadhil.config`), the
protocol's encoder counts and the errors; never a node, an app or the emulator.
"""
