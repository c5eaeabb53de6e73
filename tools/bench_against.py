"""Benchmarks of this tree against an earlier commit, side by side in one run.

Checks out ``--rev`` (default: 2e1dc39) into a temporary git worktree and runs each
benchmark script of ``tools/`` alternately from that tree and from this one
(``--rounds`` times each, the order swapped every round so neither always runs on a
warmer host), each with its own tree first on ``PYTHONPATH`` (checked: the imported
``dadhil`` must come from that tree). Every number a script writes to its ``--json``
is compared: the median over the rounds of each tree, and the ratio this / base
(for a time, below 1 is faster). The host factor (the 10^6-loop of
``python -m dadhil.app.hostcal``, 1.0 on a fast host) is printed before and after,
since these machines differ by 5x from one day to the next.

    python tools/bench_against.py --rev 2e1dc39 --json out/bench_against.json
    python tools/bench_against.py --bench "bench_codec.py" --bench "bench_sim.py" --rounds 5
    python tools/bench_against.py --bench bench_cycle.py --this-scripts   # a bench newer than --rev

Limits: the two trees share this interpreter and its installed packages; a
benchmark that does not exist in the base tree, or whose JSON keys differ there,
is compared on the keys both wrote.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BENCHES = (
    "bench_codec.py",
    "bench_sim.py",
    "bench_hil.py --long-s 10 --view-pairs 0 --record-pairs 0 --foxglove-pairs 0",
)


def _flatten(value: Any, prefix: str = "") -> dict[str, float]:
    out: dict[str, float] = {}
    if isinstance(value, dict):
        for key, item in value.items():
            out.update(_flatten(item, f"{prefix}.{key}" if prefix else str(key)))
    elif isinstance(value, list):
        for i, item in enumerate(value):
            out.update(_flatten(item, f"{prefix}[{i}]"))
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        out[prefix] = float(value)
    return out


def _env(tree: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = f"{tree / 'src'}{os.pathsep}{tree}"
    return env


def _check_tree(tree: Path) -> None:
    """The ``dadhil`` a script in ``tree`` imports is the one of ``tree``."""
    code = "import dadhil, firmware_sim; print(dadhil.__file__); print(firmware_sim.__file__)"
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=_env(tree),
        cwd=tree,  # python -c puts the working directory first on sys.path
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    for path in out:
        if not Path(path).resolve().is_relative_to(tree.resolve()):
            raise SystemExit(f"bench_against: {tree} imports {path}: not its own tree")


def host_factor(tree: Path) -> float:
    out = subprocess.run(
        [sys.executable, "-m", "dadhil.app.hostcal", "--json", "--seconds", "0.5"],
        env=_env(tree),
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return float(json.loads(out)["host_factor"])


def run_bench(tree: Path, bench: str, out: Path, scripts: Path | None = None) -> dict[str, float]:
    """``bench``'s figures run on ``tree``'s code (the script from ``scripts``, else the tree's)."""
    script, *args = shlex.split(bench)
    path = (scripts or tree) / "tools" / script
    if not path.exists():
        return {}
    cmd = [sys.executable, str(path), *args, "--json", str(out)]
    done = subprocess.run(cmd, env=_env(tree), cwd=tree, capture_output=True, text=True)
    if done.returncode != 0 or not out.exists():
        tail = (done.stderr or done.stdout).strip().splitlines()[-3:]
        raise SystemExit(f"bench_against: {tree.name}: {bench} failed: {' | '.join(tail)}")
    return _flatten(json.loads(out.read_text()))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rev", default="2e1dc39", help="the commit to compare against")
    parser.add_argument("--rounds", type=int, default=3, help="runs of each bench per tree")
    parser.add_argument(
        "--bench",
        action="append",
        help=f"a tools/ script and its options (repeatable; default: {DEFAULT_BENCHES})",
    )
    parser.add_argument(
        "--this-scripts",
        action="store_true",
        help="run this tree's benchmark scripts on both trees' code (a bench the base lacks)",
    )
    parser.add_argument("--json", help="write every figure and ratio")
    args = parser.parse_args(argv)
    benches = args.bench or list(DEFAULT_BENCHES)
    work = Path(tempfile.mkdtemp(prefix="dadhil-bench-against-"))
    base = work / "base"
    subprocess.run(
        ["git", "-C", str(ROOT), "worktree", "add", "--detach", "-q", str(base), args.rev],
        check=True,
    )
    try:
        trees = {"base": base, "this": ROOT}
        for tree in trees.values():
            _check_tree(tree)
        factor_before = host_factor(ROOT)
        print(f"host factor {factor_before:.2f}x before (1.0 on a fast host)", flush=True)
        runs: dict[str, dict[str, dict[str, list[float]]]] = {}
        for r in range(args.rounds):
            order = list(trees.items()) if r % 2 == 0 else list(reversed(trees.items()))
            for bench in benches:
                for name, tree in order:
                    scripts = ROOT if args.this_scripts else None
                    figures = run_bench(tree, bench, work / f"{name}-{r}.json", scripts)
                    per = runs.setdefault(bench, {}).setdefault(name, {})
                    for key, value in figures.items():
                        per.setdefault(key, []).append(value)
                    print(f"round {r + 1}/{args.rounds}: {name} {bench} done", flush=True)
        factor_after = host_factor(ROOT)
        report: dict[str, Any] = {
            "rev": args.rev,
            "rounds": args.rounds,
            "host_factor_before": factor_before,
            "host_factor_after": factor_after,
            "benches": {},
        }
        for bench, per in runs.items():
            print(f"\n{bench}   (median of {args.rounds}; ratio = this / {args.rev})")
            print(f"{'figure':58s} {'base':>12s} {'this':>12s} {'ratio':>7s}")
            rows = {}
            for key in sorted(set(per.get("base", {})) & set(per.get("this", {}))):
                b = statistics.median(per["base"][key])
                t = statistics.median(per["this"][key])
                ratio = t / b if b else float("nan")
                rows[key] = {"base": b, "this": t, "ratio": ratio}
                print(f"{key[:58]:58s} {b:12.4g} {t:12.4g} {ratio:7.3f}")
            report["benches"][bench] = rows
        print(
            f"\nhost factor {factor_before:.2f}x before, {factor_after:.2f}x after "
            "(1.0 on a fast host)"
        )
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(report, indent=2))
        return 0
    finally:
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], check=False
        )


if __name__ == "__main__":
    sys.exit(main())
