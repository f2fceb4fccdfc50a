"""The bump stops' implicit derivative against differentiating through their Newton iterations:
SHAC's window (the quick profile's, N = 128, h = 40, CabRide-v0) forward, its value and gradient,
and a whole training iteration, each way, the repeats interleaved, best of 7.

    python docs/bench/contact_derivative.py     (docs/performance.md, "Learning")
"""

import time

import jax

import vehjax.simulate._contact as sim
from envs.cabride import make_config
from train import shac

settings, env = shac.settings_from(shac.parse(["--profile", "quick"]))
trainer = shac.Trainer(make_config(**env), settings)
ts, stats = trainer.init(0)
implicit, through = sim._contact_forces, sim._contact_forces.fun


def build():
    fwd = jax.jit(lambda a, ts: trainer.actor_loss(a, trainer.params, stats, ts)[0])
    vg = jax.jit(lambda a, ts: jax.value_and_grad(lambda a: trainer.actor_loss(a, trainer.params, stats, ts)[0])(a))
    it = jax.jit(lambda p, t, s: trainer.iteration(p, t, s))  # (a new function: no trace shared)
    return {
        "forward window": lambda: fwd(ts.actor, ts),
        "value and gradient": lambda: vg(ts.actor, ts),
        "iteration": lambda: it(trainer.params, ts, stats),
    }


funcs = {}
for name, rule in (("implicit", implicit), ("through Newton", through)):
    sim._contact_forces = rule  # (traced now: each jit below holds the rule it was built with)
    funcs[name] = build()
    for f in funcs[name].values():
        jax.block_until_ready(f())
sim._contact_forces = implicit
best = {(k, r): float("inf") for k in funcs for r in funcs[k]}
for _ in range(7):
    for k in funcs:
        for r, f in funcs[k].items():
            t0 = time.perf_counter()
            jax.block_until_ready(f())
            best[k, r] = min(best[k, r], time.perf_counter() - t0)
steps = trainer.n * trainer.horizon
print(f"{'':20} {'implicit':>10} {'through Newton':>15} {'ratio':>6}")
for r in funcs["implicit"]:
    a, b = best["implicit", r], best["through Newton", r]
    print(f"{r:20} {1e3 * a:8.1f} ms {1e3 * b:12.1f} ms {b / a:6.2f}")
print(f"iteration: {steps / best['implicit', 'iteration']:,.0f} against {steps / best['through Newton', 'iteration']:,.0f} steps/s")
