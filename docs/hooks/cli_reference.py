"""mkdocs hook: the CLI reference of ``cli.md``, generated from the argparse parser.

The marker ``<!-- cli-reference -->`` in ``cli.md`` is replaced, at every docs build, by one
section per command and subcommand of ``sparsedeform.cli._parser()`` with its
``format_help()``, so the page cannot drift from the command line.
"""

from __future__ import annotations

import argparse
import os
from typing import Iterator

PAGE = "cli.md"
MARKER = "<!-- cli-reference -->"
WIDTH = "100"  # argparse wraps to $COLUMNS; fixed so the page does not depend on the terminal


def commands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    """Every (command path, parser) below ``parser``, depth first, in the parser's order."""
    yield prefix, parser
    for action in parser._actions:  # argparse has no public walk over subparsers
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from commands(sub, prefix + (name,))


def cli_parser() -> argparse.ArgumentParser:
    """The ``sparsedeform`` command's parser."""
    from sparsedeform.cli import _parser

    return _parser()


def markdown() -> str:
    """The generated part of the CLI reference, as Markdown."""
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = WIDTH
    try:
        lines = ["## Every command in full", ""]
        for path, sub in commands(cli_parser()):
            title = " ".join(("sparsedeform",) + path)
            level = "#" * min(3 + max(len(path) - 1, 0), 4)
            lines += [f"{level} `{title}`", "", "```text", sub.format_help().rstrip(), "```", ""]
        return "\n".join(lines)
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old


def on_page_markdown(text, page, config, files):
    if page.file.src_uri != PAGE:
        return text
    if MARKER not in text:
        raise ValueError(f"{PAGE} lacks the marker {MARKER} where the generated reference goes")
    return text.replace(MARKER, markdown())
