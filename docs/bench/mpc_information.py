"""What the causal reference gains from each thing it knows: ``train.mpc`` on the first evaluation
roads of a variant, with everything the ``mpc`` row knows (the true state, the episode's own truck,
a rear tyre's road ahead from its front tyre's) and with each taken away in turn: the rear tyres'
road ahead (each tyre's road held at its height now beyond what the preview shows), the true state
(plans from the Kalman filter's estimate, ``MpcSettings.estimated``), and then the truck (predicted
with the nominal truck, ``MpcSettings.nominal``): that plan knows what a policy of the
observation knows; ``estimated_nominal_bounded`` is it with its residuals clipped to a policy's ±1
(``MpcSettings.bounded``: the plans are otherwise unbounded).

    python docs/bench/mpc_information.py [--env CabRidePreview-v0] [--roads 9] [--only NAME ...]   (docs/results.md)
"""

import argparse
import json
import time

import numpy as np

from envs.cabride import make_config
from train import evaluate, mpc
from train.common import EVALUATION_SEEDS, roads_by_seed, variant, variant_files

SETTINGS = {
    "rear_road": mpc.DEFAULT,
    "front_only": mpc.DEFAULT._replace(rear_road=False),
    "estimated": mpc.DEFAULT._replace(estimated=True),
    "estimated_nominal": mpc.DEFAULT._replace(estimated=True, nominal=True),
    "estimated_nominal_bounded": mpc.DEFAULT._replace(estimated=True, nominal=True, bounded=True),
}
parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--env", default="CabRidePreview-v0")
parser.add_argument("--roads", type=int, default=9)
parser.add_argument("--only", nargs="+", choices=list(SETTINGS), default=list(SETTINGS))
args = parser.parse_args()
config = make_config(**variant(args.env))
roads = roads_by_seed(config, list(EVALUATION_SEEDS[: args.roads]))
fitted = variant_files(bool(config.fleet))[1]
out = {}
for name in args.only:
    t0 = time.perf_counter()
    aw = evaluate.mpc_episodes(config, roads, fitted, SETTINGS[name])["aw"]
    out[name] = float(np.mean(evaluate.weighted_rms(aw)))
    print(f"mpc ({name}): {out[name]:.4f} m/s² in {time.perf_counter() - t0:.0f} s", flush=True)
print(json.dumps({"env": args.env, "roads": args.roads, **out}))
