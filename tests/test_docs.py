"""The docs are read from the same declarations as the code."""

import pathlib
import re

from protocol import params

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_readme_parameter_table_is_the_generated_one():
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"<!-- params table:.*?-->\n(.*?)\n<!-- end params table -->", readme, re.S)
    assert block, "README lost its parameter table markers"
    assert block.group(1).strip() == params.markdown_table()


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    line = next(l for l in ci.splitlines() if "pytest" in l)
    assert line.strip() in (ROOT / "README.md").read_text()
