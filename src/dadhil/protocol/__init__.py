"""The bus contract: the CAN database, the E2E-protected codec, CRC and encoder counts.

Pure (no clock, no bus, no files but the DBC it is given). Imports only
:mod:`dadhil.errors`; every node and tool speaks the protocol through it.
"""
