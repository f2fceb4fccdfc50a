r"""The library's benchmarks, side by side in one run: ``python -m vehjax.bench [--quick] [--json]
[--out FILE] [--only GROUPS]``. The environments' rows are in :mod:`envs.bench`; ``python -m
train.bench`` runs every row of both in one process (the tables in the README and
docs/performance.md come from it).

Every row is measured in the same process on the same machine, so the ratios between rows are
what to read (absolute times on a shared machine move with its load). Rows:

The linear rows (assembly, sim, limit, grad) run truck48 with its bump stops removed
(:func:`vehjax.without_bump_stops`: the linear truck their history was measured on); the
``stops`` rows time the preset as shipped, stops and all, against it.

- ``assembly/*``: M, C, K of ``n`` truck48 parameter variants, ``jax.vmap`` (one jitted call)
  vs a plain NumPy loop over the variants (the same formulas, written in NumPy).
- ``sim/*``: truck48, passive dampers through the semi-active update (default damper lag),
  ``steps`` steps at 100 Hz from rest over ISO 8608 class-C roads, for ``n`` environments: the
  JAX batched ``rollout`` (``jit(vmap(...))``, float32 like the environment, the whole trajectory
  returned), the same with only the final state returned (the time stepping without the
  trajectory's memory traffic), a NumPy reference with the same discretised matrices (a Python
  loop over environments and steps; for large ``n`` timed on a subset of environments and
  scaled, noted), NumPy vectorised over the environments, and ``scipy.integrate.solve_ivp``
  (RK45) for n = 1. A passive controller reads no sensor, so neither side computes q̈, the
  damper-end accelerations or the velocity estimators, and the JAX rollout runs it open loop
  (its commands, the damper lag and each step's ns × ns solve computed before the loop over the
  states: once for the whole batch, its command being shared), while the NumPy reference solves
  per environment and step, as a loop over :func:`vehjax.simulate.step` would;
  ``sim/numpy-loop-open`` (n = 1024) is the per-environment loop given the same precomputation
  (the like-for-like algorithm).
- ``limit/*``: the bare batched product of the same shape, ``X @ Phi.T`` with X (n, n_state),
  ``steps`` times in a ``lax.scan``: the hardware limit of the time stepping. ``+store`` also
  stores every X (the trajectory's memory traffic). A ``sim`` row's ratio against it is the
  simulator's overhead.
- ``stops/*``: ``sim/jax-stops``, the passive rollout of the preset truck48 with its eight bump
  stops (four cab mounts, four axle), against ``sim/jax-no-stops``, the same without them (the
  closed loop's exact step vs the sub-stepped, Newton-solved one; a fixed Newton count, so the
  cost does not depend on how often the stops are in contact).
- ``grad/*``: a 10 s time-domain loss (mean squared driver-seat acceleration, float64) and its
  gradient with respect to every mount stiffness and damping (reverse mode through the scan);
  ``-unroll8``: the same pair with ``SimConfig(unroll=8)``.
- ``compile/*``: lowering + XLA compilation of each jitted entry point, reported apart from the
  run times above.

Columns: ``seconds`` is the time of one unit of the row (one batched call; for ``env`` rows one
vector step), the best of a few repeats, repeats of rows that are compared interleaved;
``steps_per_s`` is its work rate (environment-steps per second; variants per second for
assembly); ``ratio`` is this row's time per unit of work over the ``vs`` row's
(``steps_per_s[vs] / steps_per_s``): above 1 this row is slower. So a ``sim/jax`` row's ratio is
its overhead over the hardware limit, a baseline row's ratio is JAX's speed-up over it, and a
``compile`` row's ratio is compile time over one run.

The code: :mod:`bench.timing` (rows, timing), :mod:`bench.workload` (the truck and roads),
:mod:`bench.reference` (the NumPy and SciPy references), this module (the rows and their targets)
and :mod:`bench.runner` (running groups of rows, the table, the command line).
"""

from __future__ import annotations

import contextlib
import functools

import jax
import jax.numpy as jnp
import numpy as np

from .reference import NumpySim, numpy_matrices, solve_ivp_run
from .timing import Row, Settings, block, compile_seconds, measure, slowdown, target_rows
from .workload import DT, class_c_roads, linear_truck, param_variants, truck_system

GRAD_UNROLL = 8  # SimConfig.unroll of the unrolled gradient rows


def bench_assembly(s: Settings) -> list[Row]:
    from vehjax.assembly import as_jax, batched_matrices

    model = linear_truck()
    topo = model.topology
    if topo.gravity:
        raise RuntimeError("the NumPy assembly reference has no gravity stiffness")
    n = s.assembly_n
    variants = param_variants(n)
    with jax.enable_x64(True):
        pj = as_jax(variants)
        fn = jax.jit(functools.partial(batched_matrices, topo))
        t_compile, compiled = compile_seconds(fn, pj)
        one = jax.tree_util.tree_map(lambda a: a[n - 1], variants)
        M, C, K = (np.asarray(a[n - 1]) for a in compiled(pj))
        Mn, Cn, Kn = numpy_matrices(topo, one)
        for a, b in ((M, Mn), (C, Cn), (K, Kn)):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-9 * np.abs(b).max())
        params_list = [jax.tree_util.tree_map(lambda a, i=i: a[i], variants) for i in range(n)]
        times = measure(
            {
                "jax": lambda: compiled(pj),
                "numpy": lambda: [numpy_matrices(topo, p) for p in params_list],
            },
            s.repeats,
            s.min_sample_s,
        )
    return [
        Row("assembly/jax-vmap", n, times["jax"], n, note="float64; M, C, K of every variant in one jitted vmap call"),
        Row(
            "assembly/numpy-loop",
            n,
            times["numpy"],
            n,
            vs=f"assembly/jax-vmap@{n}",
            note="float64; Python loop, NumPy einsum per variant",
        ),
        Row("compile/assembly-jax-vmap", n, t_compile, None, vs=f"assembly/jax-vmap@{n}"),
    ]


def _sim_functions(sys, disc, steps):
    """The jitted JAX entry points of the simulation rows (statics closed over)."""
    from vehjax import control
    from vehjax.simulate import SimConfig, initial_state, rollout, rollout_from

    cfg = SimConfig(dt=DT)
    ctrl = control.passive()

    def traj(sys, disc, cp, roads):
        return jax.vmap(lambda r: rollout(sys, disc, cfg, r, ctrl, cp))(roads)

    def final(sys, disc, cp, roads):
        def one(r):
            state = initial_state(sys)
            _, last, _ = rollout_from(sys, disc, cfg, r, ctrl, cp, state, ctrl.init(cp, sys.b.shape[0]))
            return last.x

        return jax.vmap(one)(roads)

    def bare(X0, Phi):
        return jax.lax.scan(lambda X, _: (X @ Phi.T, None), X0, None, length=steps)[0]

    def bare_store(X0, Phi):
        return jax.lax.scan(lambda X, _: (X @ Phi.T, X), X0, None, length=steps)

    return cfg, {
        "traj": jax.jit(traj),
        "final": jax.jit(final),
        "bare": jax.jit(bare),
        "bare_store": jax.jit(bare_store),
    }


def bench_sim(s: Settings, dtype=np.float32, sizes=None, baselines=True) -> list[Row]:
    """The ``limit/*``, ``sim/*`` and ``compile/sim-jax`` rows in ``dtype`` at each batch size of
    ``sizes`` (default the settings'), with the NumPy and SciPy baselines unless ``baselines`` is
    False (the ``-f64`` rows' tag names a float64 run)."""
    from vehjax import control

    tag = "" if dtype == np.float32 else "-f64"
    dname = np.dtype(dtype).name
    sizes = s.sizes if sizes is None else sizes
    steps = s.steps
    rows: list[Row] = []
    sys, disc = truck_system(dtype)
    cfg, fns = _sim_functions(sys, disc, steps)
    command = np.asarray(control.passive_params(linear_truck())["c"], dtype)
    nps = NumpySim(sys, disc, cfg)
    all_roads = class_c_roads(max(sizes), steps).astype(dtype)
    ctx = jax.enable_x64(True) if dtype == np.float64 else contextlib.nullcontext()
    with ctx:
        sysj, discj = (jax.tree_util.tree_map(jnp.asarray, t) for t in (sys, disc))
        cp = {"c": jnp.asarray(command)}
        Phi = jnp.asarray(disc.Phi)
        for N in sizes:
            roads_np = all_roads[:N]
            sim_args = (sysj, discj, cp, jnp.asarray(roads_np))
            bare_args = (jnp.full((N, Phi.shape[0]), 1e-3, dtype), Phi)
            compiled, tc = _compile_sim(s, fns, N, sim_args, bare_args)
            calls = _jax_calls(compiled, sim_args, bare_args)
            # the NumPy baselines are timed interleaved with the JAX rows they are compared to
            # (a change of the machine's load between them would move their ratios)
            k_env = min(N, s.numpy_loop_max_envs)
            if baselines:
                calls.update(_numpy_calls(s, nps, command, roads_np, k_env, steps))
            t = measure(calls, s.repeats, s.min_sample_s)
            rows += _jax_rows(t, tc, N, Phi.shape[0], steps, tag, dname)
            if baselines:
                rows += _baseline_rows(t, N, k_env, roads_np, steps, tag, dname)
    return rows


def _compile_sim(s: Settings, fns, N, sim_args, bare_args):
    """``(compiled, compile seconds)`` of the simulation rows' entry points at batch size ``N``
    (the final-state and storing variants only from N = 1024, or in quick mode)."""
    compiled, tc = {}, {}
    for k, args in (("traj", sim_args), ("final", sim_args), ("bare", bare_args), ("bare_store", bare_args)):
        if k in ("final", "bare_store") and N < 1024 and not s.quick:
            continue
        tc[k], compiled[k] = compile_seconds(fns[k], *args)
    return compiled, tc


def _jax_calls(compiled, sim_args, bare_args) -> dict:
    """The timed calls of the JAX rows (whole trajectory, bare product; final state and storing
    product where compiled)."""
    calls = {
        "traj": lambda: compiled["traj"](*sim_args),
        "bare": lambda: compiled["bare"](*bare_args),
    }
    if "final" in compiled:
        calls["final"] = lambda: compiled["final"](*sim_args)
        calls["bare_store"] = lambda: compiled["bare_store"](*bare_args)
    return calls


def _numpy_calls(s: Settings, nps: NumpySim, command, roads_np, k_env, steps) -> dict:
    """The timed calls of the NumPy baselines: the per-environment loop on ``k_env`` environments,
    at N = 1024 that loop given the open loop's schedule, and the vectorised NumPy at its sizes."""
    N = roads_np.shape[0]
    sub = roads_np[:k_env]
    calls = {"loop": lambda: nps.run_loop(sub, command)}
    if N == 1024:  # the schedule is once per batch: left out of the per-environment time that is scaled
        sched = nps.schedule(command, steps)
        calls["loop_open"] = lambda: nps.run_loop_open(sub, sched)
    if N in s.numpy_vector_sizes:
        calls["vec"] = lambda: nps.run_vectorised(roads_np, command)
    return calls


def _jax_rows(t, tc, N, n_state, steps, tag, dname) -> list[Row]:
    """The JAX rows of batch size ``N`` from their times ``t`` and compile times ``tc``."""
    work = N * steps
    bare_key = f"limit/bare-product{tag}@{N}"
    jax_key = f"sim/jax{tag}@{N}"
    note = f"{dname}; X ({N}, {n_state}) @ Phi.T, {steps} times in lax.scan"
    rows = [Row(f"limit/bare-product{tag}", N, t["bare"], work, note=note)]
    if "bare_store" in t:
        rows.append(
            Row(
                f"limit/bare-product+store{tag}",
                N,
                t["bare_store"],
                work,
                vs=bare_key,
                note="the same, storing every X (a trajectory's memory traffic)",
            )
        )
    rows.append(
        Row(
            f"sim/jax{tag}",
            N,
            t["traj"],
            work,
            vs=bare_key,
            note=f"{dname}; jit(vmap(rollout)), whole trajectory returned",
        )
    )
    if "final" in t:
        rows.append(
            Row(
                f"sim/jax-state-only{tag}",
                N,
                t["final"],
                work,
                vs=bare_key,
                note="the same stepping, final state returned (no trajectory stored)",
            )
        )
    rows.append(Row(f"compile/sim-jax{tag}", N, tc["traj"], None, vs=jax_key))
    return rows


def _baseline_rows(t, N, k_env, roads_np, steps, tag, dname) -> list[Row]:
    """The NumPy baselines' rows of batch size ``N`` (the per-environment loops scaled from
    ``k_env`` environments to N), and at N = 1 ``solve_ivp``'s (timed here)."""
    work = N * steps
    jax_key = f"sim/jax{tag}@{N}"
    # NumPy per-environment loop: timed on at most numpy_loop_max_envs environments, scaled
    scale = N / k_env
    note = f"{dname}; Python loop over environments and steps" + (
        f"; timed on {k_env} environments, x{scale:g}" if k_env < N else ""
    )
    rows = [Row("sim/numpy-loop" + tag, N, t["loop"] * scale, work, vs=jax_key, note=note)]
    if "loop_open" in t:
        rows.append(
            Row(
                "sim/numpy-loop-open" + tag,
                N,
                t["loop_open"] * scale,
                work,
                vs=jax_key,
                note=note + "; the JAX open-loop algorithm: coefficients and 4 x 4 inverses first, once",
            )
        )
    if "vec" in t:
        rows.append(
            Row(
                "sim/numpy-vectorised" + tag,
                N,
                t["vec"],
                work,
                vs=jax_key,
                note=f"{dname}; NumPy over all environments, Python loop over steps",
            )
        )
    if N == 1:
        sys64, _ = truck_system(np.float64)
        road64 = roads_np[0].astype(np.float64)
        t_ivp = measure({"ivp": lambda: solve_ivp_run(sys64, road64, steps)}, 1, 0.0)["ivp"]
        rows.append(
            Row("sim/solve_ivp", 1, t_ivp, steps, vs=jax_key, note="float64; RK45, rtol 1e-6, atol 1e-9, max_step dt")
        )
    return rows


def bench_grad(s: Settings) -> list[Row]:
    from vehjax import control
    from vehjax.assembly import as_jax
    from vehjax.simulate import SimConfig, discretize, linear_system, output_names, outputs, rollout

    model = linear_truck()
    topo = model.topology
    steps = s.grad_steps
    iz = output_names(topo).index("driver_seat.az")
    rows: list[Row] = []
    road = class_c_roads(1, steps, seed=3)[0]
    with jax.enable_x64(True):
        base = as_jax(model.params)
        u = jnp.asarray(road)
        cp = as_jax(control.passive_params(model))
        theta = {"stiffness": base["mount"]["stiffness"], "damping": base["mount"]["damping"]}

        def make_loss(**config):
            cfg = SimConfig(dt=DT, **config)

            def loss(theta, base, u, cp):
                p = dict(base, mount=dict(base["mount"], **theta))
                sys = linear_system(topo, p)
                traj = rollout(sys, discretize(sys, DT), cfg, u, control.passive(), cp)
                return jnp.mean(outputs(sys, traj)[:, iz] ** 2)

            return loss

        args = (theta, base, u, cp)
        unrolled = make_loss(unroll=GRAD_UNROLL)
        fns = {
            "forward": jax.jit(make_loss()),
            "reverse": jax.jit(jax.grad(make_loss())),
            f"forward-unroll{GRAD_UNROLL}": jax.jit(unrolled),
            f"reverse-unroll{GRAD_UNROLL}": jax.jit(jax.grad(unrolled)),
        }
        compiled, tc = {}, {}
        for k, f in fns.items():
            tc[k], compiled[k] = compile_seconds(f, *args)
        t = measure({k: functools.partial(c, *args) for k, c in compiled.items()}, s.repeats, s.min_sample_s)
    n_par = theta["stiffness"].size + theta["damping"].size
    fwd, fwd_u = "grad/forward@1", f"grad/forward-unroll{GRAD_UNROLL}@1"
    rows.append(
        Row(
            "grad/forward",
            1,
            t["forward"],
            steps,
            note=f"float64; mean(seat az^2) over {steps * DT:g} s: system, discretisation, rollout, outputs",
        )
    )
    rows.append(
        Row(
            "grad/reverse",
            1,
            t["reverse"],
            steps,
            vs=fwd,
            note=f"jax.grad w.r.t. all {n_par} mount stiffnesses and dampings",
        )
    )
    rows.append(
        Row(
            f"grad/forward-unroll{GRAD_UNROLL}",
            1,
            t[f"forward-unroll{GRAD_UNROLL}"],
            steps,
            vs=fwd,
            note=f"SimConfig(unroll={GRAD_UNROLL}): {GRAD_UNROLL} steps per loop iteration",
        )
    )
    rows.append(
        Row(
            f"grad/reverse-unroll{GRAD_UNROLL}",
            1,
            t[f"reverse-unroll{GRAD_UNROLL}"],
            steps,
            vs=fwd_u,
            note=f"the same gradient, SimConfig(unroll={GRAD_UNROLL})",
        )
    )
    for k in fns:
        rows.append(Row(f"compile/grad-{k}", 1, tc[k], None, vs=f"grad/{k}@1"))
    return rows


def bench_stops(s: Settings) -> list[Row]:
    """``sim/jax-stops``: the passive rollout of the preset truck48 with its bump stops (whole
    trajectory, float32) against the same truck without them (``sim/jax-no-stops``), in the same
    run: the cost of the stops' sub-stepped, Newton-solved step (and of leaving the open loop,
    which a model with stops cannot use)."""
    from vehjax import control
    from vehjax.assembly import as_jax
    from vehjax.simulate import SimConfig, discrete_system, rollout

    cfg, ctrl = SimConfig(dt=DT), control.passive()
    rows: list[Row] = []
    systems = {}
    import vehjax

    for label, model in (("plain", linear_truck()), ("stops", vehjax.load_model("truck48"))):
        with jax.enable_x64(True):
            sys64, disc64 = discrete_system(model.topology, as_jax(model.params), DT)
        systems[label] = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a), jnp.float32), (sys64, disc64))
    run = jax.jit(lambda sys, disc, cp, roads: jax.vmap(lambda r: rollout(sys, disc, cfg, r, ctrl, cp).x)(roads))
    for N in [n for n in s.sizes if n <= 1024]:
        roads = jnp.asarray(class_c_roads(N, s.steps), jnp.float32)
        calls = {}
        for label, (system, disc) in systems.items():
            cp = {"c": system.c_nom}
            block(run(system, disc, cp, roads))  # compile
            calls[label] = lambda a=system, d=disc, cp=cp, r=roads: block(run(a, d, cp, r))
        t = measure(calls, s.repeats, s.min_sample_s)
        work = N * s.steps
        key = f"sim/jax-no-stops@{N}"
        plain_note, stops_note = "float32; passive truck48 without stops, whole trajectory", "the preset, 8 stops"
        rows.append(Row("sim/jax-no-stops", N, t["plain"], work, note=plain_note))
        rows.append(Row("sim/jax-stops", N, t["stops"], work, vs=key, note=stops_note))
    return rows


def bench_f64(s: Settings) -> list[Row]:
    """The float64 simulation at ``f64_size`` (none in quick mode)."""
    return [] if s.f64_size is None else bench_sim(s, np.float64, sizes=(s.f64_size,), baselines=False)


GROUPS = {"assembly": bench_assembly, "sim": bench_sim, "stops": bench_stops, "grad": bench_grad, "f64": bench_f64}


def targets(result: dict) -> list[dict]:
    """The issue's targets, read off the rows of one run: ``[{"target", "measured", "pass",
    "limit"}]`` (rows missing from a partial run, e.g. ``--quick`` or ``--only``, are left out).
    ``measured`` is a time-per-unit ratio (how many times slower the first row is than the second).
    ``limit``, for a speed-up over a NumPy loop: what a simulator that cost no more than the bare
    product (storing its trajectory, if it returns one) would measure against the same loop, the
    most that target can show on this machine; None for the others."""
    slower = slowdown(result)
    checks = []
    for n in (1024, 4096):
        for row, vs, what in (
            ("sim/jax", "limit/bare-product", "whole trajectory returned, vs the bare product"),
            (
                "sim/jax",
                "limit/bare-product+store",
                "whole trajectory returned, vs the bare product storing its trajectory",
            ),
            ("sim/jax-state-only", "limit/bare-product", "stepping (final state returned), vs the bare product"),
        ):
            checks.append(
                (
                    f"N = {n}: simulation within 3x of the bare product ({what})",
                    slower(f"{row}@{n}", f"{vs}@{n}"),
                    lambda x: x <= 3.0,
                    None,
                )
            )
    for row, bare, what in (
        ("sim/jax", "limit/bare-product+store", "whole trajectory"),
        ("sim/jax-state-only", "limit/bare-product", "stepping"),
    ):
        checks.append(
            (
                f"N = 1024: >= 100x the NumPy per-environment loop ({what})",
                slower("sim/numpy-loop@1024", f"{row}@1024"),
                lambda x: x >= 100.0,
                slower("sim/numpy-loop@1024", f"{bare}@1024"),
            )
        )
    checks.append(
        (
            "N = 1024: >= 100x the NumPy per-environment loop (stepping; like for like: the loop given the rollout's "
            "precomputation)",
            slower("sim/numpy-loop-open@1024", "sim/jax-state-only@1024"),
            lambda x: x >= 100.0,
            slower("sim/numpy-loop-open@1024", "limit/bare-product@1024"),
        )
    )
    checks.append(
        (
            "gradient <= 5x the forward run (default SimConfig)",
            slower("grad/reverse@1", "grad/forward@1"),
            lambda x: x <= 5.0,
            None,
        )
    )
    checks.append(
        (
            f"gradient <= 5x the forward run (SimConfig(unroll={GRAD_UNROLL}), both)",
            slower(f"grad/reverse-unroll{GRAD_UNROLL}@1", f"grad/forward-unroll{GRAD_UNROLL}@1"),
            lambda x: x <= 5.0,
            None,
        )
    )
    return target_rows(checks)
