"""python -m train.report: the README's and docs/results.md's tables written from the result files,
and ``--check`` failing when a figure in them differs."""

import json
import re
import types

import numpy as np
import pytest

from train import bound, evaluate, protocol, report
from train.report import Column, Commands, Row, Table, main

CABRIDE = {
    "command": "python -m train.evaluate runs/a/policy.zip --seeds 1000-1099 --save train/results/cabride.json",
    "env": "CabRide-v0",
    "seeds": "1000-1099",
    "n_roads": 100,
    "controllers": {
        "passive_tuned": {
            "score": 1.0,
            "weighted_rms": 0.9924,
            "stop_contact": 0.07,
            "roads": 100,
            "vs_lqg_fitted": {
                "score": {"change": 8.0, "ci95": [6.9, 9.1]},
                "weighted_rms": {"change": 18.2, "ci95": [16.0, 20.5]},
            },
        },
        "lqg_fitted": {"score": 0.926, "weighted_rms": 0.8396, "stop_contact": 0.26, "roads": 100},
        "policy": {
            "score": 0.87123,
            "weighted_rms": 0.79021,
            "stop_contact": 0.171,
            "roads": 100,
            "vs_lqg_fitted": {
                "score": {"change": -5.94, "ci95": [-7.1, -4.6]},
                "weighted_rms": {"change": -5.2, "ci95": [-6.0, -4.4]},
            },
            "gap_closed": {"value": 0.613, "ci95": [0.552, 0.664]},
            "seeds": [{"run": f"runs/{s}", "score": 0.87, "weighted_rms": 0.79} for s in "abc"],
            "range": {"score": [0.8601, 0.8799], "weighted_rms": [0.7834, 0.7981]},
        },
    },
}
FLEET = {
    "command": "python -m train.evaluate runs/f/policy.zip --seeds 1000-1099 --save train/results/fleet.json",
    "env": "CabRideFleet-v0",
    "seeds": "1000-1099",
    "n_roads": 100,
    "controllers": {"lqg_fitted": {"score": 0.95, "weighted_rms": 0.8632, "stop_contact": 0.3, "roads": 100}},
}
README = (
    "# Title\r\n"  # a CRLF line and trailing blanks outside the blocks, kept as they are
    "Some prose with a figure typed by hand: 0.1234   \n"
    "\n"
    "<!-- report:main -->\n"
    "stale text\n"
    "<!-- /report:main -->\n"
    "\n"
    "Between the blocks — ünïcode.\n"
    "<!-- report:variants -->\n"
    "<!-- /report:variants -->\n"
    "The end, without a final newline"
)
RESULTS_MD = "# Results\n\n## Commands\n\n<!-- report:commands -->\n<!-- /report:commands -->\n\nMore.\n"
TABLES = [
    Table(
        "README.md",
        "main",
        "controller on CabRide-v0",
        (Column("score", "score_seeds"), Column("vs lqg_fitted", "score_change"), Column("gap closed", "gap_closed")),
        (Row("tuned passive", ("cabride.json", "passive_tuned")), Row("SHAC", ("cabride.json", "policy"))),
        commands=True,
    ),
    Table(
        "README.md",
        "variants",
        "controller",
        (Column("CabRide-v0", "weighted_rms"), Column("CabRideFleet-v0", "weighted_rms")),
        (
            Row("fitted LQG", (("cabride.json", "lqg_fitted"), ("fleet.json", "lqg_fitted"))),
            Row("SHAC", (("cabride.json", "policy"), None)),
        ),
    ),
    Commands("docs/results.md", "commands", ("main", "variants")),
]
MAIN_BLOCK = """\
<!-- report:main -->

| controller on CabRide-v0 | score | vs lqg_fitted | gap closed |
|---|---:|---:|---:|
| tuned passive | 1.0000 | +8.0 % [+6.9, +9.1] | — |
| SHAC | 0.8712 (0.8601–0.8799, 3 seeds) | −5.9 % [−7.1, −4.6] | 61 % [55, 66] |

Result files and the commands that wrote them:

- CabRide-v0, roads 1000-1099 (`train/results/cabride.json`): `{command}`

<!-- /report:main -->
"""


@pytest.fixture
def repo(tmp_path):
    """A copy of the repository's layout: README.md and docs/results.md with markers, two result files."""
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_bytes(README.encode())
    (tmp_path / "docs" / "results.md").write_bytes(RESULTS_MD.encode())
    results = tmp_path / "train" / "results"
    results.mkdir(parents=True)
    for name, data in (("cabride.json", CABRIDE), ("fleet.json", FLEET)):
        (results / name).write_text(json.dumps(data))
    return tmp_path


def run(repo, *args, tables=TABLES):
    return main(["--root", str(repo), *args], tables=tables)


def test_write_then_check(repo, capsys):
    assert run(repo, "--check") == 1  # the blocks are still stale
    assert run(repo) == 0
    assert "wrote README.md" in capsys.readouterr().out
    readme = (repo / "README.md").read_bytes().decode()
    assert MAIN_BLOCK.format(command=CABRIDE["command"]) in readme
    assert "| fitted LQG | 0.8396 | 0.8632 |\n| SHAC | 0.7902 | — |\n" in readme
    commands = (repo / "docs" / "results.md").read_text()
    assert f"(`train/results/fleet.json`): `{FLEET['command']}`\n" in commands
    before = {p: p.read_bytes() for p in (repo / "README.md", repo / "docs" / "results.md")}
    assert run(repo, "--check") == 0
    assert run(repo) == 0  # nothing to rewrite
    assert {p: p.read_bytes() for p in before} == before
    assert "2 files up to date" in capsys.readouterr().out


def test_check_fails_on_an_edited_figure(repo, capsys):
    assert run(repo) == 0
    path = repo / "README.md"
    edited = path.read_bytes().replace(b"| 0.8396 |", b"| 0.8395 |")
    path.write_bytes(edited)
    capsys.readouterr()
    assert run(repo, "--check") == 1
    out = capsys.readouterr().out
    assert "README.md: differs" in out and "docs/results.md" not in out
    assert "-| fitted LQG | 0.8395 | 0.8632 |" in out and "+| fitted LQG | 0.8396 | 0.8632 |" in out
    assert path.read_bytes() == edited  # --check writes nothing


def test_text_outside_the_blocks_is_kept(repo):
    """Every byte outside the blocks, markers included, is the file's own (a CRLF, trailing blanks,
    no final newline)."""

    def outside(text):
        return re.sub(r"(<!-- report:(\w+) -->\n).*?(<!-- /report:\2 -->)", r"\1\3", text, flags=re.S)

    assert run(repo) == 0
    written = (repo / "README.md").read_bytes()
    assert written != README.encode()
    assert outside(written.decode()).encode() == outside(README).encode()


def test_number_formatting():
    assert report.number(0.79021, 4) == "0.7902"
    assert report.number(-5.94, 1) == "−5.9"
    assert report.number(5.94, 1, sign=True) == "+5.9"
    assert report.number(-0.04, 1, sign=True) == "0.0"  # no sign on a figure that rounds to zero
    assert report.number(None, 4) == "—"


def test_change_interval_and_range_cells():
    assert report.change({"change": -5.94, "ci95": [-7.1, -4.64]}) == "−5.9 % [−7.1, −4.6]"
    assert report.change({"change": 0.6, "ci95": [-0.2, 1.4]}) == "+0.6 % [−0.2, +1.4]"
    assert report.change({"change": -5.9}) == "−5.9 %"
    assert report.change(None) == "—"
    assert report.gap_closed({"value": 0.613, "ci95": [0.552, 0.664]}) == "61 % [55, 66]"
    assert report.gap_closed(None) == "—"
    policy = CABRIDE["controllers"]["policy"]
    assert report.over_seeds(policy, "weighted_rms", 4) == "0.7902 (0.7834–0.7981, 3 seeds)"
    assert report.over_seeds(CABRIDE["controllers"]["lqg_fitted"], "score", 4) == "0.9260"
    one = {"score": 0.8, "seeds": [{}], "range": {"score": [0.8, 0.8]}}
    assert report.over_seeds(one, "score", 4) == "0.8000 (0.8000–0.8000, 1 seed)"


def error(repo, capsys, tables=TABLES):
    """The one line a failing run prints, after checking its exit status 2 and that it wrote nothing."""
    files = {p: p.read_bytes() for p in repo.rglob("*.md")}
    capsys.readouterr()
    assert run(repo, tables=tables) == 2
    assert {p: p.read_bytes() for p in files} == files
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    return err


def test_errors(repo, capsys):
    (repo / "train" / "results" / "fleet.json").unlink()
    assert "fleet.json: no such result file" in error(repo, capsys)

    bad = [Table("README.md", "main", "c", (Column("score", "score"),), (Row("x", ("cabride.json", "sac")),))]
    err = error(repo, capsys, bad)
    assert "cabride.json: no controller 'sac'" in err

    ok = [Table("README.md", "main", "c", (Column("score", "score"),), (Row("x", ("cabride.json", "policy")),))]
    path = repo / "README.md"
    path.write_text(README.replace("<!-- /report:main -->\n", ""))
    assert "README.md: marker '<!-- /report:main -->' missing" in error(repo, capsys, ok)

    path.write_text(README + "\n<!-- report:main -->\n")
    assert "README.md: marker '<!-- report:main -->' appears 2 times" in error(repo, capsys, ok)

    path.write_text(README)
    assert "README.md: block 'variants' is declared by no table" in error(repo, capsys, ok)


def test_the_repository_tables_are_up_to_date(capsys):
    """Every table of README.md and docs/results.md is what the result files in train/results/ give."""
    assert main(["--check"]) == 0, capsys.readouterr().out


def test_an_edited_figure_of_the_readme_fails_the_check(tmp_path, capsys):
    """The repository's own tables: a copy of README.md, docs/results.md and the result files
    passes ``--check``; with one figure of the README's tables edited, it fails, naming the file."""
    import shutil

    from train.report import RESULTS, ROOT, TABLES

    for target in {t.target for t in TABLES}:
        (tmp_path / target).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / target, tmp_path / target)
    shutil.copytree(ROOT / RESULTS, tmp_path / RESULTS)
    assert main(["--check", "--root", str(tmp_path)]) == 0, capsys.readouterr().out
    readme = tmp_path / "README.md"
    lines = readme.read_text(encoding="utf-8").splitlines(keepends=True)
    start = lines.index("<!-- report:rl -->\n")
    row = next(i for i in range(start, len(lines)) if lines[i].startswith("| tuned passive |"))
    edited = re.sub(r"\d(?=\D*$)", lambda m: str((int(m.group()) + 1) % 10), lines[row], count=1)
    assert edited != lines[row]
    lines[row] = edited
    readme.write_text("".join(lines), encoding="utf-8")
    capsys.readouterr()
    assert main(["--check", "--root", str(tmp_path)]) == 1
    assert "README.md: differs from the result files" in capsys.readouterr().out


def test_each_result_files_bound_is_under_every_row_on_every_road():
    """The kept bound of each saved result file is at or under every controller's score on each
    of its roads (the learned rows' per-road means over their seeds; ``mpc`` on its first roads)."""
    files = sorted((report.ROOT / "train" / "results").glob("*.json"))
    assert files
    for path in files:
        controllers = json.loads(path.read_text())["controllers"]
        bound = np.array(controllers["bound"]["per_road"]["score"])
        for name, c in controllers.items():
            score = np.array(c["per_road"]["score"])
            assert np.all(bound[: len(score)] <= score), (path.name, name)


def test_each_result_files_bound_is_the_one_its_environment_reads_back():
    """Each saved result file's bound is the kept one that ``train.evaluate`` of its environment
    reads back today, under the same key: a refitted gain, a retuned baseline or a changed model
    file names another bound (:func:`train.bound.roster_files`), which must then be recomputed."""
    files = sorted((report.ROOT / "train" / "results").glob("*.json"))
    for path in files:
        result = json.loads(path.read_text())
        config = evaluate._environment([], result["env"], None, None, None)
        tuned, fitted, preview_fitted = evaluate.roster_sources(config)
        ctx = types.SimpleNamespace(
            config=config, tuned=tuned, fitted=fitted, preview_fitted=preview_fitted, bound_dir=None
        )
        seeds = protocol.REPORTED_SEEDS
        _, meta = bound.paths(ctx, seeds)
        assert meta.is_file(), (path.name, meta.name)
        kept = json.loads(meta.read_text())
        expected = json.loads(json.dumps(bound.key(config, seeds, bound.roster_files(ctx))))  # (tuples as lists)
        assert kept["key"] == expected, (path.name, meta.name)
        assert result["controllers"]["bound"]["record"]["key"] == kept["key"], path.name
        assert result["controllers"]["bound"]["per_road"]["score"] == kept["scores"], path.name
