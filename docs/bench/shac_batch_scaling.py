"""SHAC's environment steps per second against the number of trucks per window: the quick
profile's window (h = 40, CabRide-v0) at N trucks, forward, its value and gradient, and a whole
training iteration (the window's backward pass, the actor's step and the critic's regression),
best of 4, the repeats interleaved (``bench.timing.measure``).

    python docs/bench/shac_batch_scaling.py [N ...]     (default 128 512 1024; docs/performance.md, "Learning")
"""

import sys

import jax

from envs.cabride import make_config
from train import shac
from bench.timing import measure


def timings(n: int) -> tuple[int, dict[str, float]]:
    """(steps per window, best seconds of the window forward, its value and gradient, an iteration)."""
    settings, env = shac.settings_from(shac.parse(["--profile", "quick", "--num-envs", str(n)]))
    trainer = shac.Trainer(make_config(**env), settings)
    ts, stats = trainer.init(0)

    def loss(a):
        return trainer.actor_loss(a, trainer.params, stats, ts)[0]

    fwd, vg = jax.jit(loss), jax.jit(jax.value_and_grad(loss))
    funcs = {"forward": lambda: fwd(ts.actor), "vg": lambda: vg(ts.actor), "step": lambda: trainer.step(ts, stats)}
    return n * trainer.horizon, measure(funcs, repeats=4)


print(f"{'N':>6} {'forward':>18} {'value and gradient':>20} {'iteration':>18}")
for n in [int(a) for a in sys.argv[1:]] or [128, 512, 1024]:
    steps, best = timings(n)
    cells = [f"{1e3 * t:6.0f} ms {steps / t:8,.0f}/s" for t in best.values()]
    print(f"{n:>6} {cells[0]:>18} {cells[1]:>20} {cells[2]:>18}", flush=True)
