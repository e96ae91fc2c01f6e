"""The variable tables of docs/fmu-variables.md, generated from an FMU's modelDescription.

Run ``python -m cosim.fmus.docs build/fmus/PendulumPlant.fmu build/fmus/RNFCController.fmu``
to print them; ``tests/test_docs.py`` checks that docs/fmu-variables.md carries exactly these tables.
"""
from __future__ import annotations

import sys

from fmpy import read_model_description

HEADER = ("| variable | type | causality | variability | unit | default | description |\n"
          "|---|---|---|---|---|---|---|")


def _cell(text) -> str:
    # a bare '|' would end the Markdown table cell
    return "" if text is None else str(text).replace("|", "\\|")


def _default(variable) -> str:
    start = variable.start
    if start is None:
        return ""
    if variable.type == "Real":
        return repr(float(start))
    return str(start)


def variable_table(fmu_path) -> str:
    """A Markdown table of every variable of the FMU at `fmu_path`, in modelDescription order.

    Columns: name, type, causality, variability, unit, start value (the default) and
    description.
    """
    description = read_model_description(str(fmu_path))
    rows = [HEADER]
    for variable in description.modelVariables:
        unit = variable.unit if variable.type == "Real" else None
        rows.append("| " + " | ".join((
            f"`{variable.name}`", variable.type, variable.causality, variable.variability,
            _cell(unit), _default(variable), _cell(variable.description))) + " |")
    return "\n".join(rows)


def main(argv=None) -> int:
    """Print one titled table per FMU given on the command line."""
    paths = sys.argv[1:] if argv is None else argv
    for path in paths:
        name = read_model_description(str(path)).coSimulation.modelIdentifier
        print(f"### {name}\n\n{variable_table(path)}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
