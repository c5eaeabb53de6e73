"""dadhil: a hardware-in-the-loop bridge over CAN for a drive-anti-drive pendulum.

The package is split into a pure core (plant-independent control design,
observer, regulator, allocation, metrics, protocol codec) and an imperative
shell (command line, offline simulation driver, bus transports). See the README
for the map of modules.
"""

__version__ = "0.1.0"
