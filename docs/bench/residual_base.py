"""Does a residual environment's base controller know more than the controller it stands for? On a
fleet the residual's LQG maps its command through the episode's own truck's damper range, where
``train.evaluate``'s ``lqg_fitted`` maps it through the nominal range. Prints the Wk r.m.s. of a
zero residual in CabRideFleet-v0's residual environment and of ``lqg_fitted`` on the same roads.

    python docs/bench/residual_base.py [--seeds 1000-1049]   (the issue note of 2026-12-24)
"""

import argparse

import numpy as np

from envs import VARIANTS, core, policies
from envs.cabride import make_config
from train.common import LQG_FITTED_FLEET, fitted_weights, roads_by_seed
from train.evaluate import Controller, parse_seeds, run, summarise
from train.registry import fitted_arrays


def mean_rms(spec, params, controller, config, seeds) -> float:
    r = run(controller, roads_by_seed(config, seeds))
    return float(np.mean(summarise(r, np.asarray(params.stroke_limits), config.dt)["weighted_rms"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="1000-1049")
    seeds = parse_seeds(parser.parse_args().seeds)
    fleet = VARIANTS["CabRideFleet-v0"]
    residual = make_config(
        **fleet,
        observation="estimated",
        action="lqg_residual",
        lqg_gain=str(LQG_FITTED_FLEET),
        lqg_weights=fitted_weights(LQG_FITTED_FLEET),
    )
    _, spec, params = core.make_cached(residual)
    zero = Controller(spec, params, policies.zero(spec), (), ())
    print(f"zero residual: {mean_rms(spec, params, zero, residual, seeds):.4f}")
    plain = make_config(**fleet)
    _, spec, params = core.make_cached(plain)
    arrays = fitted_arrays(spec, params, LQG_FITTED_FLEET)
    lqg = Controller(spec, params, policies.lqg(spec, params), arrays, policies.lqg_init(spec, arrays))
    print(f"lqg_fitted:    {mean_rms(spec, params, lqg, plain, seeds):.4f}")


if __name__ == "__main__":
    main()
