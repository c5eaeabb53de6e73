"""dadhil.app.recording's run metadata: what a recording says of the code that made it."""

from __future__ import annotations

import subprocess
from typing import Any

import pytest

from dadhil.app import recording


def _git(answers: dict[str, Any]) -> Any:
    """A ``subprocess.run`` that answers each git command by its first argument."""

    def run(cmd: list[str], **_kwargs: Any) -> subprocess.CompletedProcess[str]:
        answer = answers[cmd[3]]
        if isinstance(answer, BaseException):
            raise answer
        return subprocess.CompletedProcess(cmd, 0, answer, "")

    return run


def test_the_revision_of_this_checkout_is_a_commit() -> None:
    rev = recording.git_revision()
    assert rev == "" or len(rev.split("-")[0]) == 40  # a checkout, or none (an sdist)


@pytest.mark.parametrize(
    ("status", "expected"),
    [
        ("", "abc"),
        (" M src/x.py\n", "abc-dirty"),
        # A slow host's git status past its 5 s: the revision, its cleanness unknown
        # (it raised TimeoutExpired out of dadhil run --record in a slowed VM).
        (subprocess.TimeoutExpired(["git"], 5), "abc-unknown"),
        (FileNotFoundError("git"), "abc-unknown"),
    ],
)
def test_a_slow_or_missing_git_status_never_fails_the_recording(
    monkeypatch: pytest.MonkeyPatch, status: Any, expected: str
) -> None:
    monkeypatch.setattr(subprocess, "run", _git({"rev-parse": "abc\n", "status": status}))
    assert recording.git_revision() == expected


def test_no_revision_when_git_cannot_say_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(subprocess, "run", _git({"rev-parse": subprocess.TimeoutExpired("g", 5)}))
    assert recording.git_revision() == ""
