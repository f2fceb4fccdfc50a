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
