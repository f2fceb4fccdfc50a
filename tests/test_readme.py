"""The README and the docs as a newcomer reads them: every marked example runs and prints what the
page shows, and every page parses as CommonMark with its code fences closed.

Markers (HTML comments, invisible on the page) before a fenced block:

- ``<!-- readme-test -->`` on a ``python`` block: it runs; a ``<!-- readme-output -->`` ``text``
  block right after it is what it must print.
- ``<!-- readme-console -->`` on a ``console`` block: each ``$ command`` line runs in a shell at
  the repository's root, and what a terminal shows, what it prints on stdout and then on stderr
  (the notes the commands print after their results), must be the lines below it, a line ``…``
  standing for any lines (``tests/test_wheel.py`` runs the README's from a wheel's install).
"""

import contextlib
import io
import re
import subprocess
from pathlib import Path

import pytest
from markdown_it import MarkdownIt

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def blocks(path: Path) -> list[dict]:
    """The fenced code blocks of a page, in order: ``{"info", "code", "marker", "line", "closed"}``
    (``marker``: the HTML comment right before it, if any)."""
    text = path.read_text(encoding="utf-8")
    lines = text.splitlines()
    out, marker = [], None
    for tok in MarkdownIt("commonmark").parse(text):
        if tok.type == "html_block":
            found = re.fullmatch(r"\s*<!--\s*(readme-[\w-]+)\s*-->\s*", tok.content)
            marker = found.group(1) if found else None
            continue
        if tok.type == "fence":
            last = lines[tok.map[1] - 1].strip() if tok.map[1] <= len(lines) else ""
            closed = tok.map[1] - 1 > tok.map[0] and last.startswith(tok.markup) and set(last) <= set(tok.markup[0])
            # a would-be closing fence with text after it is content: the block runs on to the next fence
            closed = closed and not any(line.lstrip().startswith(tok.markup) for line in tok.content.splitlines())
            out.append({"info": tok.info.strip(), "code": tok.content, "marker": marker, "line": tok.map[0] + 1})
            out[-1]["closed"] = closed
        marker = None
    return out


def examples(kind: str, pages=PAGES) -> list:
    """``pytest.param``s of the blocks marked ``kind``, with the block after each (its output)."""
    found = []
    for page in pages:
        bs = blocks(page)
        for i, b in enumerate(bs):
            if b["marker"] == kind:
                after = bs[i + 1] if i + 1 < len(bs) and bs[i + 1]["marker"] == "readme-output" else None
                found.append(pytest.param(b, after, id=f"{page.name}:{b['line']}"))
    return found


def matches(got: str, expected: str) -> bool:
    """Whether the printed lines ``got`` are ``expected``'s, a line ``…`` matching any lines."""
    pattern = "".join(
        r"(?:.*\n)*?" if line.strip() == "…" else re.escape(line.rstrip()) + r"[ \t]*\n"
        for line in expected.splitlines()
    )
    return re.fullmatch(pattern + (r"(?:.*\n)*" if expected.rstrip().endswith("…") else ""), got) is not None


def console_commands(code: str) -> list[tuple[str, str]]:
    """``[(command, expected output)]`` of a console block."""
    out = []
    for line in code.splitlines(keepends=True):
        if line.startswith("$ "):
            out.append([line[2:].strip(), ""])
        elif out:
            out[-1][1] += line
    return [tuple(c) for c in out]


def run_console(code: str, cwd=ROOT, env=None) -> None:
    for command, expected in console_commands(code):
        proc = subprocess.run(command, shell=True, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, f"{command}: {proc.stderr}"
        got = "".join(line.rstrip() + "\n" for line in (proc.stdout + proc.stderr).splitlines())
        assert matches(got, expected), f"{command}:\n{got}\nexpected:\n{expected}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_fence_is_closed(page):
    """An unclosed fence swallows the rest of the page into code (CommonMark, markdown-it)."""
    unclosed = [b["line"] for b in blocks(page) if not b["closed"]]
    assert not unclosed, f"{page.name}: code fences opened at lines {unclosed} are not closed"


def test_an_unclosed_fence_is_found(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("text\n\n```python\nx = 1\n``` and more text\n\n## A heading\n")
    assert [b["closed"] for b in blocks(page)] == [False]
    page.write_text("```python\nx = 1\n``` and text\n\n## A heading\n\n```python\ny = 2\n```\n")
    assert [b["closed"] for b in blocks(page)] == [False]  # one block, swallowing the heading
    page.write_text("```python\nx = 1\n```\n\n~~~~\ncode\n~~~~\n")
    assert [b["closed"] for b in blocks(page)] == [True, True]


def test_output_matching():
    assert matches("a\nb\nc\n", "a\n…\nc\n") and matches("a\nb\nc\n", "a\n…\n") and matches("a\n", "a\n")
    assert not matches("a\nb\n", "a\n") and not matches("a\nx\n", "a\nb\n")


def test_pages_have_tested_examples():
    assert examples("readme-test", PAGES[:1]) and examples("readme-console", PAGES[:1])


@pytest.mark.parametrize(("block", "output"), examples("readme-test"))
def test_python_example_runs(block, output):
    assert block["info"] == "python"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        exec(compile(block["code"], f"example at line {block['line']}", "exec"), {})
    out = printed.getvalue()
    if output is not None:
        assert matches("".join(line.rstrip() + "\n" for line in out.splitlines()), output["code"]), out
    if "skyhook" in block["code"]:
        assert "skyhook: seat Wk rms" in out
    if "LqgPolicy" in block["code"]:
        rms = float(out.split("LQG: seat Wk rms")[1].split()[0])
        assert 0.3 < rms < 0.62  # the skyhook example beside it scores 0.651 on this episode, the LQG 0.572


@pytest.mark.parametrize(("block", "output"), examples("readme-console"))
def test_console_example_prints_what_it_shows(block, output):
    assert block["info"] == "console" and console_commands(block["code"])
    run_console(block["code"])


def test_readme_is_a_front_page():
    """At most about 12 000 characters, and no session's run folders (runs/s13/…) or history in it:
    those belong in docs/results.md."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text) <= 12_000, len(text)
    assert not re.search(r"runs/s\d", text) and "session" not in text.lower()
