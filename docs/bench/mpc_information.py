"""What the causal reference gains from the road it knows ahead of the rear tyres: ``train.mpc``
on the first evaluation roads of a variant, with the rear tyres' road ahead known from their front
tyres' (the default, the ``mpc`` row) and without (each tyre's road held at its height now, a
front tyre's preview not carried back a wheelbase).

    python docs/bench/mpc_information.py [--env CabRidePreview-v0] [--roads 9]   (docs/results.md)
"""

import argparse
import json
import time

import numpy as np

from envs.cabride import make_config
from train import evaluate, mpc
from train.common import EVALUATION_SEEDS, roads_by_seed, variant, variant_files

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("--env", default="CabRidePreview-v0")
parser.add_argument("--roads", type=int, default=9)
args = parser.parse_args()
config = make_config(**variant(args.env))
roads = roads_by_seed(config, list(EVALUATION_SEEDS[: args.roads]))
fitted = variant_files(bool(config.fleet))[1]
out = {}
for name, settings in {"rear_road": mpc.DEFAULT, "front_only": mpc.DEFAULT._replace(rear_road=False)}.items():
    t0 = time.perf_counter()
    aw = evaluate.mpc_episodes(config, roads, fitted, settings)["aw"]
    out[name] = float(np.mean(np.sqrt(np.mean(aw**2, axis=1))))
    print(f"mpc ({name}): {out[name]:.4f} m/s² in {time.perf_counter() - t0:.0f} s", flush=True)
print(json.dumps({"env": args.env, "roads": args.roads, **out}))
