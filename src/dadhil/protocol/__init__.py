"""The bus contract: the CAN database, the E2E-protected codec, CRC and encoder counts.

``values`` (enums, typed values) and ``errors`` are the vocabulary; ``dbc`` checks a DBC
against the contract; ``codegen`` writes its fast path as a module file; ``codec`` is the
runtime (encoders, receivers); ``odrive`` is the ODrive CAN Simple codec. Pure apart from
reading the DBC and writing the generated module's cache file. Imports only
:mod:`dadhil.errors` and :mod:`dadhil.files`; every node and tool speaks the protocol
through it (docs/design.md §4).
"""
