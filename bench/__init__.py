"""The benchmarks: what vehjax and its environments do, timed against what one would write without
them (NumPy, SciPy, Gymnasium's vector env), every row side by side in one process.

``python -m train.bench`` runs every row (the library's, the environments' of ``envs.bench`` and
training's) and ``python -m vehjax.bench`` the library's alone; docs/performance.md describes the
rows and holds the tables. The modules, from the bottom up:

- :mod:`bench.timing`: a row of results, the settings of a run, timing and the machine;
- :mod:`bench.workload`: the truck, roads and discretised system the library's rows run;
- :mod:`bench.reference`: the NumPy and SciPy references, and the check that the NumPy step
  reproduces the JAX rollout (also a test oracle: tests/test_bench.py);
- :mod:`bench.library`: the library's rows and their targets;
- :mod:`bench.runner`: running groups of rows, the markdown table and the command line.
"""
