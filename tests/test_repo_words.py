"""The repository speaks of the software only: no words of how it was made (who worked on it, in which sitting, on
which branch or ticket) in any tracked file, code, tests, documents and presets alike. Facts keep their date instead
(e.g. "measured on an H200, 2026-12-16: ...")."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# sittings (the word for one followed by its number), people and roles, checkout paths, branches and tickets, and
# names carrying a sitting; the words are split so that this file does not match its own pattern
PATTERN = (
    r"\bsess"
    r"ions?[ -][0-9]|\bengin"
    r"eer|the le"
    r"ad\b|work"
    r"tree|/wor[k]/|branch .?s[0-9]|\bissues? [0-9]"
    r"|_s[0-9]+[a-z]?\b"
)


def test_no_process_words_in_the_repository():
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout: the check reads the tracked files with git grep")
    p = subprocess.run(
        ["git", "grep", "-n", "-I", "-i", "-E", PATTERN, "--", ".", f":(exclude){Path(__file__).relative_to(ROOT)}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert p.returncode in (0, 1), p.stderr
    assert p.stdout == "", "process words in tracked files:\n" + p.stdout[:5000]
