"""The whole benchmark, every row side by side in one process: ``python -m train.bench [--quick]
[--json] [--out FILE] [--only GROUPS]``: the library's rows (:mod:`vehjax.bench`: assembly,
simulation, gradient, float64) and the environments' (:mod:`envs.bench`), with the targets of both.
Rows and columns are described in :mod:`vehjax.bench`."""

from __future__ import annotations

from envs import bench as env_bench
from vehjax import bench

GROUPS = {**bench.GROUPS, **env_bench.GROUPS}


def targets(result: dict) -> list[dict]:
    return bench.targets(result) + env_bench.targets(result)


def main(argv=None) -> int:
    return bench.main(
        argv, prog="python -m train.bench", groups=GROUPS, checks=targets, description=__doc__.split("\n\n")[0]
    )


if __name__ == "__main__":
    raise SystemExit(main())
