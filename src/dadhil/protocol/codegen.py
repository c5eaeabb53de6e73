"""Code generation: a DBC's pack and unpack functions, written as one Python module file.

What it is for
    The codec's fast path is one small specialised function per message and direction,
    made from the DBC layout (start bit, length, signedness, scale, offset, range): a
    packer with the alive counter and the CRC unrolled (constant bytes folded in), and an
    unpacker with the E2E checks (docs/design.md §4.1, §4.3). :func:`module_source` writes
    them for a whole DBC as the text of one module, pure. :func:`load` puts that text in a
    file and imports it, so tracebacks, pdb, coverage and go-to-definition show its real
    lines. The file's header says it is generated, from which DBC (path, SHA-256) and by
    which generator version. DBC text reaches the source only as numbers and as ``repr``
    literals, never as code.

Where the file goes (:func:`load`, tried in order)
    1. the cache directory: ``$DADHIL_CODEC_CACHE``, else ``$XDG_CACHE_HOME/dadhil/codec``,
       else ``~/.cache/dadhil/codec``;
    2. if that cannot be written: ``<tempdir>/dadhil-codec-<uid>``, used only if it is this
       user's own directory, closed to others (mode 0700);
    3. if neither can: the same source compiled in memory under a ``<dadhil generated …>``
       name whose lines are registered in :mod:`linecache`, so tracebacks still show them
       (pdb too; coverage does not follow it).

    The file is ``dadhil_dbc_<hash>.py``, the hash of its own text (apart from the DBC path
    line), which holds the DBC's SHA-256 and :data:`GENERATOR_VERSION`: a changed DBC or
    generator makes another file, and the same DBC from another path shares it. Before it
    is imported, a file is compared with the text the generator makes now; one that
    differs (truncated, edited) is rewritten. Writes go to a temporary file that
    ``os.replace`` puts in place, so processes that start together (the emulator and the
    controller) never see half a file. Old files are not removed.

Command line
    ``python -m dadhil.protocol.codegen [DBC]`` checks the DBC (default: the packaged one),
    makes its module if needed and prints its path (exit 1 if it could only be compiled in
    memory).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import importlib.machinery
import importlib.util
import linecache
import math
import os
import py_compile
import re
import stat
import sys
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

from dadhil.errors import DadhilError
from dadhil.protocol import crc
from dadhil.protocol.dbc import SOURCE_SIGNAL, CheckedDbc, MessageSpec, SignalSpec

__all__ = [
    "CACHE_ENV",
    "GENERATOR_VERSION",
    "GeneratedModule",
    "Packer",
    "Unpacker",
    "cache_dir",
    "load",
    "main",
    "module_source",
]

GENERATOR_VERSION = 2
"""Raised when the generated text changes meaning (the file name follows the text anyway)."""

CACHE_ENV = "DADHIL_CODEC_CACHE"
"""Environment variable naming the cache directory (overrides the XDG default)."""

_PATH_LINE = "# DBC file: "  # the one header line that may differ between equal modules
_PATH_LINE_RE = re.compile(r"^# DBC file: .*$", re.MULTILINE)

Packer = tuple[Callable[..., bytes], Callable[[], int], Callable[[int], None]]
"""``(pack(*values) -> bytes, get_counter(), set_counter(value))`` of one encoder."""
Unpacker = tuple[
    Callable[[Any], tuple[Any, ...]],
    Callable[[], tuple[int, ...]],
    Callable[[], None],
    Callable[[], None],
    Callable[[], tuple[Any, int]],
    Callable[[Any, int], None],
]
"""``(unpack(data) -> values, counts(), reset(), clear_counts(), get_state(), set_state(last,
accepted))`` of one receiver: ``get_state`` gives the last accepted counter (-1: none; per
source, a dict) and the accepted count, ``set_state`` puts them back (a compiled cycle kernel
that checked frames on the receiver's behalf hands its state over so)."""


# ---------------------------------------------------------------- source text (pure)


def _zero_run_name(count: int, final: bool) -> str:
    return f"_Z{count}{'F' if final else ''}"


def _crc_expression(
    frame_id: int, byte_exprs: list[str | None], zero_runs: set[tuple[int, bool]]
) -> str:
    """Unrolled CRC over ``byte_exprs`` (None = constant zero byte) after the data ID.

    Leading constant bytes are folded into the start register; runs of zero
    bytes collapse into one lookup of a precomputed run table; the final XOR
    is folded into the last table. The run tables used go into ``zero_runs``.
    """
    register = crc.data_id_register(frame_id)
    ops: list[tuple[str, str | int]] = []
    for expr in byte_exprs:
        if expr is not None:
            ops.append(("T", expr))
        elif not ops:
            register = crc.TABLE[register]
        elif ops[-1][0] == "Z":
            ops[-1] = ("Z", int(ops[-1][1]) + 1)
        else:
            ops.append(("Z", 1))
    if not ops:
        return str(register ^ crc.XOR_OUT)
    text = str(register)
    for index, (kind, arg) in enumerate(ops):
        final = index == len(ops) - 1
        if kind == "T":
            text = f"{'_TF' if final else '_T'}[{text} ^ {arg}]"
        else:
            zero_runs.add((int(arg), final))
            text = f"{_zero_run_name(int(arg), final)}[{text}]"
    return text


def _byte_expression(byte: int, parts: list[tuple[str, int, int, bool]]) -> str | None:
    """Expression for payload byte ``byte`` from raw ints ``(var, start, length, masked)``.

    ``masked`` is False when the variable is known to be in ``[0, 2**length)``.
    """
    low = 8 * byte
    terms = []
    for var, start, length, masked in parts:
        end = start + length
        if end <= low or start >= low + 8:
            continue
        full = (1 << length) - 1
        need_mask = masked or end > low + 8
        if start <= low:
            shift = low - start
            mask = (full >> shift) & 0xFF
            term = f"({var} >> {shift})" if shift else var
        else:
            shift = start - low
            mask = (full << shift) & 0xFF
            term = f"({var} << {shift})"
        terms.append(f"({term} & {mask})" if need_mask else term)
    return " | ".join(terms) if terms else None


_STRUCT_CODES = {16: "h", 32: "i", 64: "q"}


def _raw_from_data(sig: SignalSpec) -> str:
    """Expression reading the raw value of a non-struct signal from ``data``."""
    first, last = sig.start // 8, (sig.start + sig.length - 1) // 8
    pieces = [f"data[{first}]"]
    pieces += [f"(data[{j}] << {8 * (j - first)})" for j in range(first + 1, last + 1)]
    combined = pieces[0] if len(pieces) == 1 else "(" + " | ".join(pieces) + ")"
    shift = sig.start - 8 * first
    text = f"({combined} >> {shift})" if shift else combined
    if shift or sig.start + sig.length != 8 * (last + 1):
        text = f"({text} & {(1 << sig.length) - 1})"
    if sig.signed:
        half = 1 << (sig.length - 1)
        text = f"(({text} ^ {half}) - {half})"
    return text


def _physical(sig: SignalSpec, raw: str) -> str:
    # Same operations in the same order as cantools, so results are bit-identical.
    if sig.is_identity:
        return raw
    text = f"{raw} * {sig.scale!r}"
    return f"{text} + {sig.offset!r}" if sig.offset else text


def raw_bounds(sig: SignalSpec) -> tuple[int, int]:
    """The raw values whose physical value is inside the signal's DBC range."""
    a = (sig.minimum - sig.offset) / sig.scale
    b = (sig.maximum - sig.offset) / sig.scale
    lo, hi = min(a, b), max(a, b)
    return max(sig.raw_min, math.ceil(lo - 1e-9)), min(sig.raw_max, math.floor(hi + 1e-9))


def _tag(spec: MessageSpec) -> str:
    return f"x{spec.frame_id:03X}"


def _signal_note(index: int, sig: SignalSpec) -> str:
    unit = f" {sig.unit!r}" if sig.unit else ""
    return f"v{index} {sig.name!r} [{sig.minimum!r}, {sig.maximum!r}]{unit}"


def _packer_source(spec: MessageSpec, zero_runs: set[tuple[int, bool]]) -> list[str]:
    """``make_pack_x…(out_of_range)``: ``pack(*values) -> bytes`` with counter and CRC."""
    params = [f"v{i}" for i in range(len(spec.fields))]
    notes: list[str] = []
    body: list[str] = []
    parts: list[tuple[str, int, int, bool]] = []
    for i, name in enumerate(spec.fields):
        sig = spec.signals[name]
        notes.append(f"    # {_signal_note(i, sig)}")
        body.append(f"        if not ({sig.minimum!r} <= v{i} <= {sig.maximum!r}):")
        body.append(f"            v{i} = out_of_range({i}, v{i})")
        if sig.is_identity:
            body.append(f"        r{i} = round(v{i})")
        elif sig.offset:
            body.append(f"        r{i} = round((v{i} - {sig.offset!r}) / {sig.scale!r})")
        else:
            body.append(f"        r{i} = round(v{i} / {sig.scale!r})")
        # Load-time checks keep an unsigned raw value within its bits: no mask needed.
        parts.append((f"r{i}", sig.start, sig.length, sig.signed))
    parts.append(("c", spec.counter.start, spec.counter.length, False))
    body.append("        c = counter")
    byte_exprs: dict[int, str | None] = {}  # payload bytes except the CRC's
    for j in range(spec.length):
        if j == spec.crc_byte:
            continue
        expr = _byte_expression(j, parts)
        if expr is not None:
            body.append(f"        b{j} = {expr}")
        byte_exprs[j] = None if expr is None else f"b{j}"
    crc_expr = _crc_expression(spec.frame_id, list(byte_exprs.values()), zero_runs)
    body.append(f"        b{spec.crc_byte} = {crc_expr}")
    body.append("        counter = (c + 1) & 15")
    args = ", ".join(
        f"b{j}" if (j == spec.crc_byte or byte_exprs[j] is not None) else "0"
        for j in range(spec.length)
    )
    body.append(f"        return _pack{spec.length}({args})")
    return [
        f"def make_pack_{_tag(spec)}(out_of_range):",
        f'    """Packer of {spec.name!r} (ID 0x{spec.frame_id:03X}) with its own alive counter.',
        "",
        "    pack(v0, ...) takes physical values in field order; out_of_range(index, value)",
        "    returns the value to send instead, or raises.",
        '    """',
        *notes,
        "    counter = 0",
        "",
        f"    def pack({', '.join(params)}):",
        "        nonlocal counter",
        *body,
        "",
        "    def get_counter():",
        "        return counter",
        "",
        "    def set_counter(value):",
        "        nonlocal counter",
        "        counter = value",
        "",
        "    return pack, get_counter, set_counter",
    ]


def _unpacker_source(
    spec: MessageSpec, zero_runs: set[tuple[int, bool]], structs: dict[str, str]
) -> list[str]:
    """``make_unpack_x…(max_jump)``: ``unpack(data) -> values`` with the E2E checks."""
    name, fid = repr(spec.name), f"0x{spec.frame_id:03X}"
    crc_inputs: list[str | None] = [f"data[{j}]" for j in range(spec.length) if j != spec.crc_byte]
    crc_expr = _crc_expression(spec.frame_id, crc_inputs, zero_runs)
    counter_expr = _raw_from_data(spec.counter)

    # Byte-aligned 16/32/64-bit signals come out of one struct call.
    aligned = sorted((spec.signals[f] for f in spec.fields), key=lambda s: s.start)
    aligned = [s for s in aligned if s.start % 8 == 0 and s.length in _STRUCT_CODES]
    raw_of: dict[str, str] = {}
    struct_line = ""
    if aligned:
        fmt, pos = "<", 0
        names: list[str] = []
        for s in aligned:
            fmt += "x" * (s.start // 8 - pos)
            code = _STRUCT_CODES[s.length]
            fmt += code if s.signed else code.upper()
            pos = s.start // 8 + s.length // 8
            var = f"r{len(names)}"
            names.append(var)
            raw_of[s.name] = var
        unpack_name = f"_unpack_{_tag(spec)}"
        structs[unpack_name] = fmt
        struct_line = f"        {', '.join(names)}, = {unpack_name}(data)"
    notes = [f"    # {_signal_note(i, spec.signals[f])}" for i, f in enumerate(spec.fields)]
    values = []
    # A signal whose DBC range is narrower than its raw field (State [0|3] in 8 bits)
    # can carry a value no sender may send: rejected like a bad CRC, after the
    # counter (the frame did come from its sender), counted as "value".
    range_checks: list[str] = []
    for field_name in spec.fields:
        sig = spec.signals[field_name]
        raw = raw_of.get(field_name) or _raw_from_data(sig)
        lo, hi = raw_bounds(sig)
        if lo > sig.raw_min or hi < sig.raw_max:
            var = f"q{len(range_checks) // 4}"
            range_checks += [
                f"        {var} = {raw}",
                f"        if not {lo} <= {var} <= {hi}:",
                "            n_value += 1",
                f"            raise SignalValueError({name}, {fid}, "
                f'{field_name!r} f" {{{var}}} outside [{lo}, {hi}]")',
            ]
            raw = var
        values.append(_physical(sig, raw))

    length = spec.length
    check = [
        "        nonlocal n_ok, n_dlc, n_crc, n_stale, n_jump, n_value"
        + ("" if spec.per_source_e2e else ", last"),
        f"        if len(data) != {length}:",
        "            n_dlc += 1",
        f'            raise DlcError({name}, {fid}, f"DLC {{len(data)}}, expected {length}")',
        f"        x = {crc_expr}",
        f"        if x != data[{spec.crc_byte}]:",
        "            n_crc += 1",
        f'            raise CrcError({name}, {fid}, f"CRC 0x{{data[{spec.crc_byte}]:02X}}, '
        'computed 0x{x:02X}")',
        f"        c = {counter_expr}",
    ]
    if spec.per_source_e2e:
        key = _raw_from_data(spec.signals[SOURCE_SIGNAL])
        check += [f"        k = {key}", "        last = lasts.get(k, -1)"]
        store, state_init = (
            "lasts[k] = c",
            "    lasts = {}  # last accepted counter by source",
        )
        reset_body = ["        lasts.clear()"]
        state_set = [
            "        nonlocal n_ok",
            "        lasts.clear()",
            "        lasts.update(value)",
            "        n_ok = accepted",
        ]
    else:
        store, state_init = "last = c", "    last = -1  # last accepted counter, -1: none yet"
        reset_body = ["        nonlocal last", "        last = -1"]
        state_set = [
            "        nonlocal last, n_ok",
            "        last = value",
            "        n_ok = accepted",
        ]
    check += [
        "        if last >= 0:",
        "            d = (c - last) & 15",
        "            if d == 0:",
        "                n_stale += 1",
        f'                raise StaleCounterError({name}, {fid}, f"counter {{c}} repeated")',
        "            if d > max_jump:",
        "                n_jump += 1",
        "                p = last",
        f"                {store}",
        '                m = f"counter jumped {p} -> {c} (max step {max_jump})"',
        f"                raise CounterJumpError({name}, {fid}, m)",
        f"        {store}",
    ]
    if struct_line:
        check.append(struct_line)
    check += [*range_checks, "        n_ok += 1"]
    check.append(f"        return ({', '.join(values)},)")
    return [
        f"def make_unpack_{_tag(spec)}(max_jump):",
        f'    """Unpacker of {spec.name!r} (ID 0x{spec.frame_id:03X}) with its E2E state.',
        "",
        "    unpack(data) checks DLC, CRC and alive counter (a step of 1..max_jump) and",
        "    returns the physical values in field order; counts() are (accepted, dlc,",
        "    crc, stale, counter_jump, value).",
        '    """',
        *notes,
        state_init,
        "    n_ok = n_dlc = n_crc = n_stale = n_jump = n_value = 0",
        "",
        "    def unpack(data):",
        *check,
        "",
        "    def counts():",
        "        return (n_ok, n_dlc, n_crc, n_stale, n_jump, n_value)",
        "",
        "    def reset():",
        *reset_body,
        "",
        "    def clear_counts():",
        "        nonlocal n_ok, n_dlc, n_crc, n_stale, n_jump, n_value",
        "        n_ok = n_dlc = n_crc = n_stale = n_jump = n_value = 0",
        "",
        "    def get_state():",
        f"        return ({'dict(lasts)' if spec.per_source_e2e else 'last'}, n_ok)",
        "",
        "    def set_state(value, accepted):",
        *state_set,
        "",
        "    return unpack, counts, reset, clear_counts, get_state, set_state",
    ]


def module_source(dbc: CheckedDbc) -> str:
    """The generated module of ``dbc``: a header, shared tables, two factories per message.

    ``PACKERS[frame_id](out_of_range)`` returns a :data:`Packer`,
    ``UNPACKERS[frame_id](max_jump)`` an :data:`Unpacker`. Pure.
    """
    zero_runs: set[tuple[int, bool]] = set()
    structs: dict[str, str] = {}
    blocks: list[list[str]] = []
    specs = sorted(dbc.messages.values(), key=lambda s: s.frame_id)
    for spec in specs:
        pack = _packer_source(spec, zero_runs)
        unpack = _unpacker_source(spec, zero_runs, structs)
        rule = f"# {'-' * 60} {spec.name!r} (ID 0x{spec.frame_id:03X})"
        blocks.append([rule, "", "", *pack, "", "", *unpack])
    lengths = sorted({spec.length for spec in specs})
    tables = [
        f"{_zero_run_name(count, final)} = zero_run_table({count}, final={final})"
        for count, final in sorted(zero_runs)
    ]
    head = [
        f"# Generated by dadhil.protocol.codegen, generator version {GENERATOR_VERSION}.",
        "# DO NOT EDIT: the codec compares this file with what the generator makes before",
        "# importing it and rewrites it when they differ. Its name is a hash of its text.",
        f"# DBC sha256: {dbc.sha256}",
        f"{_PATH_LINE}{dbc.path!r} (first loaded from; equal DBCs share this file)",
        "# This file's path: python -m dadhil.protocol.codegen [DBC]",
        '"""Pack and unpack functions of one dadhil DBC (see dadhil.protocol.codegen).',
        "",
        "PACKERS[frame_id](out_of_range) -> (pack, get_counter, set_counter);",
        "UNPACKERS[frame_id](max_jump) -> (unpack, counts, reset, clear_counts, get_state,",
        "set_state).",
        '"""',
        "",
        "import struct",
        "",
        "from dadhil.protocol.crc import TABLE as _T",
        "from dadhil.protocol.crc import TABLE_FINAL as _TF",
        "from dadhil.protocol.crc import zero_run_table",
        "from dadhil.protocol.errors import (",
        "    CounterJumpError,",
        "    CrcError,",
        "    DlcError,",
        "    SignalValueError,",
        "    StaleCounterError,",
        ")",
        "",
        "# CRC register after a run of n constant zero bytes (F: final XOR folded in).",
        *tables,
        *(f'_pack{n} = struct.Struct("{n}B").pack' for n in lengths),
        *(f'{name} = struct.Struct("{fmt}").unpack_from' for name, fmt in structs.items()),
    ]
    lines = list(head)
    for block in blocks:
        lines += ["", "", *block]
    lines += ["", "", "PACKERS = {"]
    lines += [f"    0x{s.frame_id:03X}: make_pack_{_tag(s)},  # {s.name!r}" for s in specs]
    lines += ["}", "UNPACKERS = {"]
    lines += [f"    0x{s.frame_id:03X}: make_unpack_{_tag(s)},  # {s.name!r}" for s in specs]
    lines += ["}", ""]
    return "\n".join(lines)


def _normalised(source: str) -> str:
    """``source`` without the DBC path (equal DBCs from two paths share one module)."""
    return _PATH_LINE_RE.sub(_PATH_LINE.rstrip(), source, count=1)


def _module_name(source: str) -> str:
    digest = hashlib.sha256(_normalised(source).encode("utf-8", "surrogatepass")).hexdigest()
    return f"dadhil_dbc_{digest[:20]}"


# ---------------------------------------------------------------- the file and its import


@dataclass(frozen=True, eq=False)
class GeneratedModule:
    """The imported generated module of one DBC.

    Attributes:
        module: the module (``PACKERS``, ``UNPACKERS``).
        path: its file, or None when it could only be compiled in memory.
    """

    module: ModuleType
    path: str | None

    def packer(self, frame_id: int, out_of_range: Callable[[int, float], float]) -> Packer:
        """A new packer of ``frame_id`` (counter 0); ``out_of_range`` handles bad values."""
        made: Packer = self.module.PACKERS[frame_id](out_of_range)
        return made

    def unpacker(self, frame_id: int, max_jump: int) -> Unpacker:
        """A new unpacker of ``frame_id`` with fresh E2E state and counts."""
        made: Unpacker = self.module.UNPACKERS[frame_id](max_jump)
        return made


def cache_dir() -> Path | None:
    """The preferred cache directory (see the module docstring); None if there is no home."""
    override = os.environ.get(CACHE_ENV)
    if override:
        return Path(override).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg and os.path.isabs(xdg):  # the XDG spec ignores a relative path
        return Path(xdg) / "dadhil" / "codec"
    try:
        return Path.home() / ".cache" / "dadhil" / "codec"
    except RuntimeError:  # no HOME and no passwd entry
        return None


def _private_temp_dir() -> Path | None:
    """``<tempdir>/dadhil-codec-<uid>`` if it is (or can be made) ours alone, else None."""
    uid = os.getuid()
    path = Path(tempfile.gettempdir()) / f"dadhil-codec-{uid}"
    try:
        path.mkdir(mode=0o700, exist_ok=True)
        st = os.lstat(path)
    except OSError:
        return None
    # Another user's directory (or a link) could hand us their code to import.
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != uid or st.st_mode & 0o077:
        return None
    return path


def _read(path: Path) -> str | None:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError):  # missing, unreadable or not text: (re)write it
        return None


def _write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so a reader sees the old file or the whole new one."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as out:
            out.write(text)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _write_bytecode(path: Path) -> None:
    # Validated by the source's hash, not its mtime: a file rewritten within the same
    # second at the same size cannot be served an old .pyc.
    if sys.dont_write_bytecode:
        return
    with contextlib.suppress(OSError, py_compile.PyCompileError):
        py_compile.compile(
            str(path),
            doraise=True,
            invalidation_mode=py_compile.PycInvalidationMode.CHECKED_HASH,
        )


def _ensure_file(directory: Path, name: str, source: str) -> Path:
    """The module file in ``directory``, (re)written unless it holds ``source``.

    Raises:
        OSError: the directory cannot be made or written.
    """
    path = directory / f"{name}.py"
    existing = _read(path)
    if existing is not None and _normalised(existing) == _normalised(source):
        return path
    directory.mkdir(parents=True, exist_ok=True)
    _write_atomic(path, source)
    _write_bytecode(path)
    return path


def _import_file(name: str, path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:  # not for a .py path
        raise ImportError(f"cannot import {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        sys.modules.pop(name, None)
        raise
    return module


def _compile_in_memory(name: str, source: str) -> ModuleType:
    """The last resort: no file, the lines served by linecache under a ``<…>`` name."""
    filename = f"<dadhil generated {name}>"
    # An mtime of None: linecache.checkcache keeps the entry (there is no file to stat).
    linecache.cache[filename] = (len(source), None, source.splitlines(True), filename)
    module = importlib.util.module_from_spec(
        importlib.machinery.ModuleSpec(name, None, origin=filename)
    )
    code = compile(source, filename, "exec")
    exec(code, module.__dict__)  # no directory could be written: see the module docstring
    sys.modules[name] = module
    return module


def load(dbc: CheckedDbc) -> GeneratedModule:
    """Generate ``dbc``'s module, write it to the cache unless it is there, and import it.

    Falls back as the module docstring says: the cache directory, a private temporary
    directory, then compiled in memory (``path`` None). Safe when several processes load
    the same DBC at once.
    """
    source = module_source(dbc)
    name = _module_name(source)
    for where in (cache_dir, _private_temp_dir):  # the second only if the first fails
        directory = where()
        if directory is None:
            continue
        try:
            path = _ensure_file(directory, name, source)
            return GeneratedModule(_import_file(name, path), str(path))
        except OSError:
            continue
    return GeneratedModule(_compile_in_memory(name, source), None)


# ---------------------------------------------------------------- command line


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dadhil.protocol.codegen",
        description="Print the path of the generated codec module of a DBC (made if needed).",
    )
    parser.add_argument("dbc", nargs="?", type=Path, help="DBC file (default: the packaged one)")
    args = parser.parse_args(argv)
    try:
        generated = load(CheckedDbc.load(args.dbc))
    except DadhilError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if generated.path is None:
        tried = [str(d) for d in (cache_dir(), _private_temp_dir()) if d is not None]
        print(
            f"no directory could be written ({', '.join(tried) or 'none'}): "
            f"compiled in memory as {getattr(generated.module.__spec__, 'origin', '?')}",
            file=sys.stderr,
        )
        return 1
    print(generated.path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
