"""The documentation site builds with ``mkdocs build --strict`` (every page in the nav, every link
resolved, the API reference generated from the docstrings by mkdocstrings)."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_docs_build_strictly(tmp_path):
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    api = (tmp_path / "site" / "api" / "index.html").read_text()
    for name in ("load_model", "rollout", "CabRideConfig", "compile_cache"):
        assert name in api, name
    assert (tmp_path / "site" / "environments" / "index.html").exists()
    for role in (":func:`", ":class:`", ":math:`", ".. math::"):  # the docstrings' reST, as Markdown
        assert role not in api, role
    assert 'class="arithmatex"' in api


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
