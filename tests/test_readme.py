"""The README stays a first-hour guide: its quick-start commands are what CI runs, it is short and has contents."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")


def _quick_start_commands() -> list[str]:
    section = README.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    return [block.strip() for block in re.findall(r"```sh\n(.*?)```", section, flags=re.S)]


def test_quick_start_has_one_install_one_main_job_one_test_command():
    assert _quick_start_commands() == ['python -m pip install -e ".[test]"', "rnfc-cosim paper",
                                       "python -m pytest"]


def test_ci_runs_the_readme_install_and_test_commands():
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    install, _, test = _quick_start_commands()
    assert install in ci
    assert any(line.strip() == test for line in ci)


def test_readme_is_short_and_its_contents_list_every_section():
    assert len(README.encode("utf-8")) <= 16_000, "the README is a first-hour guide: move reference material to docs/"
    contents = README.split("## Contents", 1)[1].split("\n## ", 1)[0]
    sections = [line[3:] for line in README.splitlines() if line.startswith("## ") and line != "## Contents"]
    for section in sections:
        assert f"[{section}](#" in contents, section
