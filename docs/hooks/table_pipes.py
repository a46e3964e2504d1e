"""mkdocs hook: `a\\|b` inside a code span of a table row renders as `a|b`.

GitHub's tables need the pipe in a code span escaped (`--mode keyframe\\|capture`) and drop
the backslash; Python-Markdown keeps code spans whole in tables and would print it. The
sources stay GitHub-correct; the site gets the plain pipe.
"""

from __future__ import annotations

import re

SPAN = re.compile(r"`[^`\n]*`")


def on_page_markdown(text, page, config, files):
    lines = text.split("\n")
    for i, line in enumerate(lines):
        if line.lstrip().startswith("|") and "\\|" in line:
            lines[i] = SPAN.sub(lambda m: m.group(0).replace("\\|", "|"), line)
    return "\n".join(lines)
