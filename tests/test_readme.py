"""The README stays true: its quick-start commands are what CI runs, its variable tables are the FMUs'."""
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


@pytest.mark.fmu
def test_variable_tables_match_the_fmus(built_fmus):
    from cosim.fmus.docs import variable_table

    for name, path in built_fmus.items():
        heading = f"#### {name}\n\n"
        assert heading in README, name
        documented = README.split(heading, 1)[1].split("\n\n", 1)[0].strip()
        assert documented == variable_table(path), f"README table of {name} is stale: " \
            "regenerate it with python -m cosim.fmus.docs build/fmus/*.fmu"
