"""``python -m vehjax.bench [--quick] [--json] [--out FILE] [--only GROUPS]``: the library's benchmark
rows alone (assembly, sim, stops, grad, f64). The benchmark is not part of the library: its code is
the top-level :mod:`bench` package (the rows and columns: :mod:`bench.library`; ``python -m
train.bench`` runs every row). This module is only the entry point."""

from bench.runner import main

if __name__ == "__main__":
    raise SystemExit(main())
