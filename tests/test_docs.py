"""The docs are read from the same declarations as the code."""

import pathlib
import re

import pytest

from firmware_emu.cli import emu_parser, sim_parser
from host.cli import ahrs, export, imports, log, noise, tune, view
from host.cli.helptext import doc_parser
from protocol import params

PARSERS = {"razor-log": log.parser, "razor-ahrs": ahrs.parser, "razor-import": imports.parser,
           "razor-export": export.parser, "razor-noise": noise.parser, "razor-tune": tune.parser,
           "razor-view": view.parser, "razor-emu": emu_parser, "razor-sim": sim_parser}

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_the_parameter_table_of_the_protocol_page_is_the_generated_one():
    page = (ROOT / "docs" / "protocol.md").read_text()
    block = re.search(r"<!-- params table:.*?-->\n(.*?)\n<!-- end params table -->", page, re.S)
    assert block, "docs/protocol.md lost its parameter table markers"
    assert block.group(1).strip() == params.markdown_table()


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    line = next(l for l in ci.splitlines() if "pytest" in l)
    assert line.strip() in (ROOT / "README.md").read_text()


DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def anchors(page: pathlib.Path) -> set[str]:
    """The anchors GitHub makes of a page's headings (outside code blocks): lower case, the
    punctuation but hyphens dropped, spaces as hyphens, a repeated one numbered."""
    made: dict[str, int] = {}
    fenced = False
    for line in page.read_text().splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and (heading := re.match(r"#{1,6} +(.*?) *#* *$", line)):
            slug = re.sub(r"[^\w\- ]", "", heading.group(1).lower()).replace(" ", "-")
            made[slug] = made.get(slug, -1) + 1
            if made[slug]:
                made[f"{slug}-{made[slug]}"] = 0
    return set(made)


def test_every_page_is_linked_from_the_readme_and_every_link_resolves():
    readme = (ROOT / "README.md").read_text()
    pages = DOCS[1:]
    assert pages
    for page in pages:
        assert f"docs/{page.name}" in readme, f"README does not link docs/{page.name}"
    for doc in DOCS:
        for target, anchor in re.findall(r"\]\(([^)#\s]*)(?:#([^)\s]*))?\)", doc.read_text()):
            if "://" in target or target.startswith("mailto:"):
                continue
            linked = doc.parent / target if target else doc
            assert linked.exists(), f"{doc.name} links {target}, which is not there"
            if anchor and linked.suffix == ".md":
                assert anchor in anchors(linked), f"{doc.name} links {target}#{anchor}: no such heading"


def test_every_page_named_in_the_text_is_there():
    """A page named in prose (``as DESIGN.md has it``), not a link's words, is one that exists, by
    that name, beside the page or from the project folder."""
    for doc in DOCS:
        prose = re.sub(r"\[[^\]]*\]\([^)]*\)", "", doc.read_text())
        for name in re.findall(r"(?<![\w./-])([\w./-]+\.md)\b", prose):
            assert (doc.parent / name).exists() or (ROOT / name).exists(), f"{doc.name} names {name}, which is not there"


@pytest.mark.parametrize("name", sorted(PARSERS))
def test_every_option_and_argument_has_help_and_no_help_shows_markup(name):
    ap = PARSERS[name]()
    assert [a.dest for a in ap._actions if not a.help] == []
    assert "``" not in ap.format_help()


def test_help_wraps_between_words_keeping_literals_and_hyphenated_names_whole(monkeypatch):
    monkeypatch.setenv("COLUMNS", "40")
    doc = ("prog: one line.\n\n    prog ARGS\n\n"
           + " ".join(f"w{i} ``--emulate --speed 100`` razor-view" for i in range(30)) + "\n\nAnother paragraph.\n")
    text = doc_parser("prog", doc).format_help()
    assert "``" not in text and max(map(len, text.splitlines())) <= 40
    assert text.count("--emulate --speed 100") == text.count("razor-view") == 30
    assert "razor-view\n\nAnother paragraph." in text
