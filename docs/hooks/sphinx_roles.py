"""griffe extension: the docstrings' Sphinx roles as checked links of the API reference.

The package's docstrings are numpy style with Sphinx roles (``:func:`load_examples```,
``:meth:`Model.fit```). mkdocstrings renders Markdown, so this rewrites each role into an
autorefs cross-reference when it names a public object of the reference (resolved the way
Sphinx would: the enclosing class, the enclosing public module, then the package), and into
plain code otherwise (private helpers, the standard library). A cross-reference that the
reference does not render fails the strict build, so the links cannot rot. It also turns
reST's ``text::`` literal-block marker into ``text:`` (the indented block is Markdown code),
and gives attributes without a docstring the Sphinx ``#:`` comment above them, or for class
fields the comment at the end of their line (``rotation: np.ndarray  # (3, 3), det +1``).
"""

from __future__ import annotations

import re
from typing import Any, Optional

import griffe

ROLE = re.compile(r":(?:func|meth|class|data|attr|mod|exc|obj):`(~?)([\w.]+)`")
LITERAL = re.compile(r"(\S)::[ \t]*$", re.MULTILINE)
PACKAGE = "sparsedeform"


class SphinxRoles(griffe.Extension):
    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        if pkg.name != PACKAGE:
            return
        public = {str(name) for name in (pkg.exports or ())}
        for obj in _objects(pkg):
            if obj.is_attribute and obj.docstring is None:
                text = _comment(obj)
                if text:
                    obj.docstring = griffe.Docstring(text, lineno=obj.lineno, parent=obj)
            if obj.docstring is not None:
                obj.docstring.value = _rewrite(obj.docstring.value, obj, pkg, public)


def _objects(obj: griffe.Object):
    yield obj
    for member in obj.members.values():
        if not member.is_alias:
            yield from _objects(member)


def _comment(obj: griffe.Object) -> str:
    """The ``#:`` comment lines right above an attribute, or a class field's end-of-line comment."""
    lines = obj.module.lines
    if not obj.lineno or obj.lineno > len(lines):
        return ""
    above = []
    i = obj.lineno - 2
    while i >= 0 and lines[i].strip().startswith("#:"):
        above.insert(0, lines[i].strip()[2:].strip())
        i -= 1
    if above:
        return " ".join(above)
    line = lines[obj.lineno - 1]
    if obj.parent is not None and obj.parent.is_class and "  # " in line:
        return line.split("  # ", 1)[1].strip()
    return ""


def _rewrite(text: str, obj: griffe.Object, pkg: griffe.Module, public: set[str]) -> str:
    def role(m: re.Match) -> str:
        short, target = m.group(1), m.group(2)
        shown = target.rsplit(".", 1)[-1] if short else target
        path = _resolve(target, obj, pkg, public)
        return f"[`{shown}`][{PACKAGE}.{path}]" if path else f"`{shown}`"

    return LITERAL.sub(r"\1:", ROLE.sub(role, text))


def _resolve(target: str, obj: griffe.Object, pkg: griffe.Module, public: set[str]) -> Optional[str]:
    """The path below the package under which the reference renders ``target``, or None."""
    name = target[len(PACKAGE) + 1:] if target.startswith(PACKAGE + ".") else target
    parts = name.split(".")
    candidates = []
    scope = obj if obj.is_class else obj.parent
    while scope is not None and not scope.is_module:
        if scope.is_class:
            candidates.append(f"{scope.name}.{name}")
        scope = scope.parent
    if obj.module.name in public:  # a public module such as sparsedeform.tracks
        candidates.append(f"{obj.module.name}.{name}")
    candidates += [".".join(parts[i:]) for i in range(len(parts))]
    for c in candidates:
        if c.split(".")[0] in public and not any(p.startswith("_") for p in c.split(".")) and _exists(pkg, c):
            return c
    return None


def _exists(pkg: griffe.Module, path: str) -> bool:
    try:
        pkg[path]
    except (KeyError, griffe.AliasResolutionError, griffe.CyclicAliasError):
        return False
    return True
