"""A Griffe extension for the API reference: the docstrings' reST markup as Markdown.

The library's docstrings are written for Sphinx-style readers (``:func:`x```, ``:math:`x```,
``.. math::`` blocks), which mkdocstrings renders as Markdown, so the roles would show as text.
Before rendering, each docstring's roles become code spans (``~a.b`` shows ``b``, as in Sphinx),
its math arithmatex's ``$…$`` and ``$$…$$``, its ``>>>`` examples fenced code (Markdown would
quote them) and the ``::`` that opens a literal block ``:`` (``mkdocs.yml`` loads this by path).
"""

from __future__ import annotations

import re

import griffe

ROLE = re.compile(r":(?:py:)?(?:func|class|meth|mod|data|attr|obj|exc|const):`(~?)([^`]+)`")
MATH = re.compile(r":math:`([^`]+)`")
DIRECTIVE = re.compile(r"^(\s*)\.\. math::\s*(.*)$")
DOCTEST = re.compile(r"^(\s*)>>>( |$)")
PROMPT = re.compile(r"^(>>>|\.\.\.)( |$)")
LITERAL = re.compile(r"(?<=\S)::$", re.M)


def _role(m: re.Match) -> str:
    name = m.group(2)
    return f"`{name.rsplit('.', 1)[-1] if m.group(1) else name}`"


def _math_blocks(lines: list[str]) -> list[str]:
    """Each ``.. math::`` directive (its argument and the lines indented under it) as a ``$$`` block."""
    out, i = [], 0
    while i < len(lines):
        m = DIRECTIVE.match(lines[i])
        if not m:
            out.append(lines[i])
            i += 1
            continue
        indent, body = m.group(1), [m.group(2)] if m.group(2).strip() else []
        i += 1
        while i < len(lines) and (not lines[i].strip() or len(lines[i]) - len(lines[i].lstrip()) > len(indent)):
            body.append(lines[i].strip())
            i += 1
        body = [b for b in body if b]
        out += [""] if out and out[-1].strip() else []  # a paragraph of its own
        out += [f"{indent}$$", *(indent + b for b in body), f"{indent}$$", ""]
    return out


def _doctest_blocks(lines: list[str]) -> list[str]:
    """Each doctest block (a ``>>>`` line to the next blank line) as fenced code: Python without the
    prompts, or with them (``pycon``) where the block shows output."""
    out, i = [], 0
    while i < len(lines):
        m = DOCTEST.match(lines[i])
        if not m:
            out.append(lines[i])
            i += 1
            continue
        indent, block = m.group(1), []
        while i < len(lines) and lines[i].strip():
            block.append(lines[i][len(indent) :])
            i += 1
        if all(PROMPT.match(b) for b in block):
            lang, block = "python", [PROMPT.sub("", b) for b in block]
        else:
            lang = "pycon"
        out += [""] if out and out[-1].strip() else []
        out += [f"{indent}```{lang}", *(indent + b for b in block), f"{indent}```"]
    return out


def markdown(text: str) -> str:
    """``text`` with its reST roles, math, doctest blocks and ``::`` as Markdown (other text unchanged)."""
    text = "\n".join(_doctest_blocks(_math_blocks(text.split("\n"))))
    text = LITERAL.sub(":", text)
    return ROLE.sub(_role, MATH.sub(lambda m: f"${m.group(1).strip()}$", text))


class RestToMarkdown(griffe.Extension):
    def on_object(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = markdown(obj.docstring.value)
