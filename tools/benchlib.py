"""What the benchmark scripts of ``tools/`` share, importable on any tree's code.

:func:`host_factor` is ``python -m dadhil.app.hostcal``'s host factor without
importing dadhil (the scripts run against older trees too, through
``tools/bench_against.py --this-scripts``, and some of those trees lack hostcal).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

_LOOP = compile("s = 0\nfor i in range(10**6):\n    s += i\n", "<host loop>", "exec")


def host_factor() -> float:
    """The 10^6-loop at module level (as ``python -c`` runs it), best of 3, over its
    60 ms on a fast host: 1.0 on a fast host, about 6 on a Raspberry Pi 4."""
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        exec(_LOOP, {})
        best = min(best, time.perf_counter() - t0)
    return best / 0.06


def write_json(path: str | None, report: dict[str, Any]) -> None:
    """``report`` as indented JSON at ``path`` (its directory made), if a path was given."""
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(report, indent=2))
