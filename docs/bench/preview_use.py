"""How much a trained policy uses its preview: the policy on the first evaluation roads of its own
environment with the observation as it is and with the preview's block zeroed (a flat road ahead,
the rest of the observation untouched: the truck still meets the real road).

    python docs/bench/preview_use.py DIR/policy.zip [--roads 9]   (docs/results.md)
"""

import argparse
import json
import time

import numpy as np

from envs.cabride import make_config
from train.common import EVALUATION_SEEDS, roads_by_seed
from train.evaluate import LearnedPolicy, run, weighted_rms

parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
parser.add_argument("policy")
parser.add_argument("--roads", type=int, default=9)
args = parser.parse_args()
learned = LearnedPolicy(args.policy)
config = make_config(**learned.env_options)
if not config.preview:
    raise SystemExit(f"preview_use: error: {args.policy} was trained without a preview")
seeing = learned.controller(config)
roads = roads_by_seed(config, list(EVALUATION_SEEDS[: args.roads]))
n = seeing.spec.preview_size  # the observation's last block (envs.core.observation)


def blind(policy_params, obs, state, key):
    return learned.policy(policy_params, obs.at[..., -n:].set(0.0), state, key)


out = {}
for name, policy in {"as_observed": learned.policy, "preview_zeroed": blind}.items():
    t0 = time.perf_counter()
    aw = run(seeing._replace(policy=policy), roads)["aw"]
    out[name] = float(np.mean(weighted_rms(np.asarray(aw, np.float64))))
    print(f"{name}: {out[name]:.4f} m/s² in {time.perf_counter() - t0:.0f} s", flush=True)
print(json.dumps({"policy": args.policy, "roads": args.roads, **out}))
