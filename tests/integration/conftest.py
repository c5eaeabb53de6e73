"""Fixtures shared by the integration tests (helpers to import: ``emulator_process``)."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator

import pytest


@pytest.fixture
def bus_dir() -> Iterator[str]:
    """A private unixcan base directory; a short path (a socket path stays under 108 bytes)."""
    base = tempfile.mkdtemp(prefix="dht")
    yield base
    shutil.rmtree(base, ignore_errors=True)
