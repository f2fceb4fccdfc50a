"""The documentation site builds with ``mkdocs build --strict`` (every page in the nav, every link
resolved, the API reference generated from the docstrings by mkdocstrings), and the built pages
read right offline: math rendered by the KaTeX in the site, lists as lists, docstring examples as
code, and nothing in the site but pages and their assets."""

import html
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
KATEX = ("katex/katex.min.js", "katex/contrib/auto-render.min.js", "katex/render.js")  # in this order
MATH = re.compile(r'<(span|div) class="arithmatex">(.*?)</\1>', re.S)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    site = tmp_path_factory.mktemp("docs") / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site)],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return site


def _pages(site):
    return {p: p.read_text() for p in sorted(site.rglob("*.html"))}


def _scripts(site, page, text):
    """Each script the page loads: its ``src`` as written and the file it names in the site (404.html
    names them from the site's root)."""
    srcs = re.findall(r'<script[^>]*\ssrc="([^"]+)"', text)
    return [(s, ((site if s.startswith("/") else page.parent) / s.split("?")[0].lstrip("/")).resolve()) for s in srcs]


def test_docs_build_strictly(site):
    api = (site / "api" / "index.html").read_text()
    for name in ("load_model", "rollout", "CabRideConfig", "compile_cache"):
        assert name in api, name
    assert (site / "environments" / "index.html").exists()
    for role in (":func:`", ":class:`", ":math:`", ".. math::"):  # the docstrings' reST, as Markdown
        assert role not in api, role
    assert 'class="arithmatex"' in api


def test_pages_load_scripts_and_math_assets_from_the_site(site):
    for page, text in _pages(site).items():
        for src, path in _scripts(site, page, text):
            assert not re.match(r"https?:", src), f"{page.relative_to(site)} loads {src}"
            assert path.is_file(), f"{page.relative_to(site)}: {src} is not in the site"
    css = (site / "katex" / "katex.min.css").read_text()
    fonts = re.findall(r"url\((fonts/[^)]+\.woff2)\)", css)  # woff2 comes first: browsers load no other
    assert len(fonts) > 10
    for font in fonts:
        assert (site / "katex" / font).is_file(), font


def test_math_is_left_to_the_local_katex(site):
    """Every ``\\(`` and ``\\[`` of a page is in an arithmatex element, and every page with one loads
    the site's KaTeX, its auto-render and ``render.js`` (which renders the arithmatex elements)."""
    pages = set()
    for page, text in _pages(site).items():
        body = re.sub(r"<(pre|code|script)\b.*?</\1>", "", MATH.sub("", text), flags=re.S)
        for raw in ("\\(", "\\["):
            assert raw not in body, f"{page.relative_to(site)}: {raw} outside an arithmatex element"
        if MATH.search(text):
            pages.add(str(page.relative_to(site)))
            loaded = [path for _, path in _scripts(site, page, text)]
            wanted = [(site / name).resolve() for name in KATEX]
            assert [p for p in loaded if p in wanted] == wanted, f"{page.relative_to(site)}: {loaded}"
    assert {"api/index.html", "environments/index.html"} <= pages
    render = (site / "katex" / "render.js").read_text()
    assert ".arithmatex" in render and "renderMathInElement" in render


@pytest.mark.skipif(shutil.which("node") is None, reason="needs node to run the site's KaTeX")
def test_every_formula_renders_in_the_sites_katex(site):
    formulas = sorted({html.unescape(m[1]).strip() for text in _pages(site).values() for m in MATH.findall(text)})
    assert len(formulas) > 100
    script = (
        "const katex = require(process.argv[1]); const bad = [];"
        "for (const f of JSON.parse(require('fs').readFileSync(0, 'utf8'))) {"
        "  try { katex.renderToString(f.slice(2, -2), {displayMode: f[1] === '[', throwOnError: true}); }"
        "  catch (e) { bad.push(f + ': ' + e.message); } }"
        "console.log(JSON.stringify(bad));"
    )
    proc = subprocess.run(
        ["node", "-e", script, str(site / "katex" / "katex.min.js")],
        input=json.dumps(formulas),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads(proc.stdout) == []


def test_lists_are_lists(site):
    """A list with no blank line before it is a paragraph whose lines start with "- "."""
    for page, text in _pages(site).items():
        for p in re.findall(r"<p>(.*?)</p>", text, re.S):
            lines = re.sub(r"<[^>]+>", "", p).split("\n")
            assert not [line for line in lines if line.startswith("- ")], f"{page.relative_to(site)}: {p[:200]}"


def test_nested_list_items_are_indented_four_spaces():
    """Python-Markdown nests a list item four spaces in; at two it joins its parent's list."""
    for md in sorted((ROOT / "docs").glob("*.md")):
        fenced = False
        for n, line in enumerate(md.read_text().split("\n"), 1):
            fenced ^= line.lstrip().startswith("```")
            assert fenced or not re.match(r" {1,3}[-*+] ", line), f"{md.name}:{n}: {line}"


def test_api_examples_are_code_not_blockquotes(site):
    """A docstring's ``>>>`` example, taken as Markdown, is a blockquote three deep."""
    api = (site / "api" / "index.html").read_text()
    assert "<blockquote>" not in api
    code = [html.unescape(re.sub(r"<[^>]+>", "", pre)) for pre in re.findall(r"<pre\b.*?</pre>", api, re.S)]
    assert [c for c in code if 'free=["cab_*.stiffness.z", "cab_*.damping.z"])' in c]  # sysid's example


def test_site_holds_only_pages_and_their_assets(site):
    stray = [
        str(p.relative_to(site))
        for p in site.rglob("*")
        if p.suffix in (".py", ".sh", ".json") and p.relative_to(site) != Path("search/search_index.json")
    ]
    assert stray == []
    assert not (site / "bench").exists()


def test_rest_roles_and_math_become_markdown():
    sys.path.insert(0, str(ROOT / "docs"))
    try:
        from griffe_rest import markdown
    finally:
        sys.path.remove(str(ROOT / "docs"))
    text = (
        "See :func:`~envs.core.preview`, :class:`envs.core.EnvState` and :math:`x^2`.\n"
        ".. math:: a = b\n\n.. math::\n\n    c = d\n    + e\n\nafter"
    )
    assert markdown(text) == (
        "See `preview`, `envs.core.EnvState` and $x^2$.\n\n$$\na = b\n$$\n\n$$\nc = d\n+ e\n$$\n\nafter"
    )
    example = "Use::\n\n    a = 1\n\n>>> f(a,\n...   b)  # *b*\n>>>\n\n  >>> f(a)\n  2\n\nafter"
    assert markdown(example) == (
        "Use:\n\n    a = 1\n\n```python\nf(a,\n  b)  # *b*\n\n```\n\n  ```pycon\n  >>> f(a)\n  2\n  ```\n\nafter"
    )
