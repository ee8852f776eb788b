"""The programs' --help from their module docstrings: the first paragraph is the description and the
paragraphs after the synopsis are the epilog. Each paragraph is wrapped to the terminal like the
options' help, no line is broken at a hyphen (razor-view, heading-wrap, razor-YYYYMMDD-HHMMSS stay
whole), and the docstrings' reStructuredText literals (``--scenario --speed 100``) are shown without
their backticks and never broken across lines.
"""

from __future__ import annotations

import argparse
import re
import textwrap

from protocol.programs import add_common

LITERAL = re.compile(r"``(.+?)``", re.S)
NO_BREAK = "\xa0"  # textwrap and argparse split at ASCII whitespace only


class HelpFormatter(argparse.HelpFormatter):
    """argparse's formatter with paragraphs kept apart, words whole at hyphens, literals whole."""

    def _wrap(self, text: str, width: int, indent: str = "") -> list[str]:
        text = LITERAL.sub(lambda m: re.sub(r"\s+", NO_BREAK, m.group(1)), text)
        lines = textwrap.wrap(self._whitespace_matcher.sub(" ", text).strip(), width, initial_indent=indent,
                              subsequent_indent=indent, break_on_hyphens=False, break_long_words=False)
        return [line.replace(NO_BREAK, " ") for line in lines]

    def _split_lines(self, text, width):
        return self._wrap(text, width)

    def _fill_text(self, text, width, indent):
        return "\n\n".join("\n".join(self._wrap(paragraph, width, indent)) for paragraph in text.split("\n\n"))


def doc_parser(prog: str, doc: str) -> argparse.ArgumentParser:
    """An ArgumentParser whose help is the program's docstring doc: its first paragraph, then the
    options, then the paragraphs after the synopsis (the second paragraph, the usage argparse writes),
    then the exit codes every program shares; with --version."""
    paragraphs = doc.strip().split("\n\n")
    return add_common(argparse.ArgumentParser(prog=prog, description=paragraphs[0],
                                              epilog="\n\n".join(paragraphs[2:]) or None,
                                              formatter_class=HelpFormatter))
