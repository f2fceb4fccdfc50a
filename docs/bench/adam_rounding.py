"""What moving the bound's descent to ``optax.adam`` did to its figures: ``train.evaluate``'s bound on
the first roads of CabRide-v0 with ``train.optim.adam_keep_best`` (optax) and with Adam written out
as ``train.optim`` had it before commit 1f05570, in one process; prints each road's and the mean
Wk r.m.s. of both.

    python docs/bench/adam_rounding.py [--roads 3]   (docs/results.md)
"""

import argparse
import contextlib
import io
import json

import jax.numpy as jnp
import numpy as np

from train import evaluate, optim


def written_out(value_and_grad, x, iters, lr, eps, log=None):
    """``train.optim.adam_keep_best`` before commit 1f05570 (the bias corrections in float64)."""
    m, v = jnp.zeros_like(x), jnp.zeros_like(x)
    best_x, best = x, None
    for i in range(1, iters + 2):
        cost, g = value_and_grad(x)
        better = jnp.ones_like(cost, bool) if best is None else cost < best
        best = cost if best is None else jnp.where(better, cost, best)
        best_x = jnp.where(better.reshape(better.shape + (1,) * (x.ndim - better.ndim)), x, best_x)
        if i > iters:
            break
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        x = x - lr * (m / (1 - 0.9**i)) / (jnp.sqrt(v / (1 - 0.999**i)) + eps)
    return best_x, None


parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--roads", type=int, default=3)
args = parser.parse_args()
bound = {}
for name, adam in (("optax", optim.adam_keep_best), ("written out", written_out)):
    evaluate.adam_keep_best = adam
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        evaluate.main(["--seeds", f"1000-{999 + args.roads}", "--mpc-roads", "0", "--json"])
    bound[name] = np.asarray(json.loads(out.getvalue())["controllers"]["bound"]["per_road"]["weighted_rms"])
for name, aw in bound.items():
    print(f"{name:12s} per road {np.array2string(aw, precision=5)}, mean {aw.mean():.5f} m/s²")
diff = np.abs(bound["optax"] - bound["written out"])
mean_diff = abs(bound["optax"].mean() - bound["written out"].mean())
print(f"largest difference per road {diff.max():.1e}, of the mean {mean_diff:.1e}")
