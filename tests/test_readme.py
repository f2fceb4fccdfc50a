"""The README's marked examples run as written."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parent.parent / "README.md"
BLOCKS = re.findall(r"<!-- readme-test -->\s*```python\n(.*?)```", README.read_text(), re.S)


def test_readme_has_tested_examples():
    assert BLOCKS


@pytest.mark.parametrize("code", BLOCKS)
def test_readme_example_runs(code, capsys):
    exec(compile(code, str(README), "exec"), {})
    if "skyhook" in code:
        assert "skyhook: seat Wk rms" in capsys.readouterr().out
    if "LqgPolicy" in code:
        rms = float(capsys.readouterr().out.split("LQG: seat Wk rms")[1].split()[0])
        assert 0.3 < rms < 0.62  # the skyhook example above scores 0.651 on this episode, the LQG 0.572
