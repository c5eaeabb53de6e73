"""What ``dadhil sim`` and ``dadhil compare`` write: the Markdown table, JSON files, plots.

The table is parsed by an independent Markdown implementation (markdown-it-py, with
the GitHub table extension), not by string matching; the plots are checked as files
(a PNG signature and header, a sensible size), never pixel by pixel.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import pytest
from markdown_it import MarkdownIt
from markdown_it.token import Token

from dadhil.app import report
from dadhil.app.cli import main
from dadhil.app.report import (
    METRIC_COLUMNS,
    Variant,
    compare_markdown,
    fmt_metric,
    md_cell,
    plot_compare,
    plot_run,
    run_compare,
    save_json,
)
from dadhil.app.sim import SimResult
from dadhil.config import load_scenario
from dadhil.errors import DadhilError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

Results = dict[str, tuple[Variant, SimResult]]


@pytest.fixture(scope="module")
def paper_compare(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Results]:
    """The whole ablation of the paper scenario, once, into a directory that did not exist."""
    out = tmp_path_factory.mktemp("cmp") / "nested" / "out"
    return out, run_compare(load_scenario("paper"), out)


# ------------------------------------------------------------------ compare.md


def _tables(text: str) -> list[tuple[list[str], list[list[str]]]]:
    """Every table in ``text`` as (header cells, body rows), via markdown-it's token stream."""
    tokens = MarkdownIt("commonmark").enable("table").parse(text)
    tables: list[tuple[list[str], list[list[str]]]] = []
    rows: list[list[str]] = []
    section = ""
    header: list[str] = []
    body: list[list[str]] = []
    for tok in tokens:
        if tok.type == "table_open":
            header, body = [], []
        elif tok.type in ("thead_open", "tbody_open"):
            section = tok.type
        elif tok.type == "tr_open":
            rows.append([])
        elif tok.type == "inline" and rows:
            rows[-1].append(_text(tok))
        elif tok.type == "tr_close":
            row = rows.pop()
            if section == "thead_open":
                header = row
            else:
                body.append(row)
        elif tok.type == "table_close":
            tables.append((header, body))
    return tables


def _text(tok: Token) -> str:
    """The rendered text of an inline token (escapes resolved, code spans kept)."""
    return "".join(child.content for child in tok.children or [])


def test_compare_md_is_one_table_with_a_cell_per_metric(paper_compare):
    out, results = paper_compare
    text = (out / "compare.md").read_text(encoding="utf-8")
    assert text == compare_markdown(load_scenario("paper"), results)
    tables = _tables(text)
    assert len(tables) == 1, "compare.md renders no table (or more than one)"
    header, body = tables[0]
    assert len(header) == 1 + len(METRIC_COLUMNS)
    assert header == ["design", *(title for _, title, _ in METRIC_COLUMNS)]
    assert "max |e| [rad]" in header  # the escaped pipes render as pipes
    assert len(body) == len(results) + 1  # every design and the paper's own figures
    for row in body:
        assert len(row) == len(header), row


def test_compare_md_cells_hold_the_numbers(paper_compare):
    out, results = paper_compare
    _, body = _tables((out / "compare.md").read_text(encoding="utf-8"))[0]
    by_label = {row[0]: row[1:] for row in body}
    for variant, res in results.values():
        cells = by_label[variant.label]
        expected = [fmt_metric(k, res.metrics.get(k), res.metrics) for k, _, _ in METRIC_COLUMNS]
        assert cells == expected
        # Or this test checks nothing: the cells are numbers, the same as the metrics.
        for (key, _, _), cell in zip(METRIC_COLUMNS, cells, strict=True):
            value = res.metrics.get(key)
            if value is None:
                assert cell in ("never", "-")
            else:
                assert float(cell) == pytest.approx(value, rel=1e-3, abs=1e-6)
    paper_row = by_label["the paper's own figures (no reference, no units given)"]
    assert paper_row[0] == "0.18" and paper_row[2] == "2.4"


def test_column_titles_stay_plain_for_the_terminal():
    titles = [title for _, title, _ in METRIC_COLUMNS]
    assert "max |e| [rad]" in titles
    assert not any("\\" in t for t in titles)


def test_md_cell_escapes_what_would_split_a_cell():
    assert md_cell("max |e| [rad]") == "max \\|e\\| [rad]"
    assert md_cell("a\\") == "a\\\\"
    pipe, backslash = md_cell("x|y"), md_cell("p\\")
    header, body = _tables(f"| {pipe} | b |\n| --- | --- |\n| {backslash} | q |\n")[0]
    assert header == ["x|y", "b"] and body == [["p\\", "q"]]


# ------------------------------------------------------------------ save_json


def test_save_json_writes_and_replaces_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "s.json"
    save_json(path, {"a": 1})
    save_json(path, {"a": 2, "b": [1.5, None]})
    assert json.loads(path.read_text()) == {"a": 2, "b": [1.5, None]}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.json"]


def test_save_json_refuses_a_directory_before_writing(tmp_path):
    target = tmp_path / "adir"
    target.mkdir()
    with pytest.raises(DadhilError, match="is a directory") as info:
        save_json(target, {"a": 1})
    assert str(target) in str(info.value) and "\n" not in str(info.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir"]  # no adir.tmp
    assert list(target.iterdir()) == []


def test_save_json_never_creates_a_missing_directory(tmp_path):
    path = tmp_path / "missing" / "s.json"
    with pytest.raises(DadhilError, match="does not exist") as info:
        save_json(path, {"a": 1})
    assert str(path) in str(info.value)
    assert list(tmp_path.iterdir()) == []


def test_save_json_payload_error_writes_nothing(tmp_path):
    path = tmp_path / "s.json"
    path.write_text("old\n")
    with pytest.raises(TypeError):
        save_json(path, {"a": object()})
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.json"]


@pytest.mark.parametrize("failure", [OSError(28, "No space left on device"), KeyboardInterrupt()])
def test_save_json_failure_removes_the_temporary(tmp_path, monkeypatch, failure):
    path = tmp_path / "s.json"
    path.write_text("old\n")
    real_replace = Path.replace
    calls: list[Path] = []

    def failing_replace(self: Path, target: Any) -> Path:
        calls.append(self)
        assert self.exists(), "the temporary file should exist when it is renamed"
        raise failure

    monkeypatch.setattr(Path, "replace", failing_replace)
    expected = DadhilError if isinstance(failure, OSError) else KeyboardInterrupt
    with pytest.raises(expected) as info:
        save_json(path, {"a": 1})
    monkeypatch.setattr(Path, "replace", real_replace)
    assert calls, "or this test checks nothing: the write never reached the rename"
    if isinstance(failure, OSError):
        message = str(info.value)
        assert str(path) in message and "No space left on device" in message
        assert ".tmp" not in message  # the user's path, not ours
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.json"]


# ------------------------------------------------------------------ plots


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE, f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def test_compare_png_is_a_real_png(paper_compare):
    out, _ = paper_compare
    png = out / "compare.png"
    assert 30_000 < png.stat().st_size < 5_000_000
    width, height = _png_size(png)
    assert 800 <= width <= 3000 and 600 <= height <= 3000
    assert sorted(p.name for p in out.iterdir()) == ["compare.json", "compare.md", "compare.png"]


def test_plot_run_writes_a_real_png_and_svg(paper_compare, tmp_path):
    _, results = paper_compare
    for key in ("dual_observer", "single_none"):  # with and without an observer
        png = tmp_path / f"{key}.png"
        plot_run(results[key][1], png)
        assert 30_000 < png.stat().st_size < 5_000_000
        width, height = _png_size(png)
        assert 800 <= width <= 3000 and 800 <= height <= 3000
    svg = tmp_path / "run.SVG"  # the suffix chooses the format, in any case
    plot_run(results["dual_observer"][1], svg)
    assert svg.read_text(encoding="utf-8").lstrip().startswith("<?xml")
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


@pytest.mark.parametrize("which", ["run", "compare"])
def test_plot_never_creates_a_missing_directory(paper_compare, tmp_path, which):
    _, results = paper_compare
    path = tmp_path / "nonexistent" / "x.png"
    with pytest.raises(DadhilError, match="does not exist") as info:
        if which == "run":
            plot_run(results["dual_observer"][1], path)
        else:
            plot_compare(results, path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    assert list(tmp_path.iterdir()) == []


def test_plot_refuses_a_directory_and_an_unknown_suffix(paper_compare, tmp_path):
    result = paper_compare[1]["dual_observer"][1]
    with pytest.raises(DadhilError, match="is a directory"):
        plot_run(result, tmp_path)
    with pytest.raises(DadhilError, match=r"\.pdf, \.png or \.svg"):
        plot_run(result, tmp_path / "x.jpgx")
    assert list(tmp_path.iterdir()) == []


def test_run_compare_refuses_a_file_as_output_directory_before_any_run(tmp_path, monkeypatch):
    target = tmp_path / "file"
    target.write_text("")

    def no_run(*args: Any, **kwargs: Any) -> SimResult:
        raise AssertionError("simulated before checking the output directory")

    monkeypatch.setattr(report, "simulate", no_run)
    with pytest.raises(DadhilError, match="not a directory"):
        run_compare(load_scenario("paper"), target)


def test_cli_sim_plot_into_a_missing_directory_is_one_line(tmp_path, capsys):
    path = tmp_path / "nonexistent" / "x.png"
    status = main(["sim", "--scenario", "paper", "--plot", str(path), "--quiet"])
    err = capsys.readouterr().err
    assert status == 2
    assert err.count("\n") == 1 and err.startswith("dadhil: error: ") and str(path) in err
    assert list(tmp_path.iterdir()) == []
