"""``python -m train``: train a semi-active cab-damping policy on CabRide-v0.

    python -m train [--algo ppo|sac] ...     Stable-Baselines3 PPO or SAC: train.ppo (its options: --help)
    python -m train --algo shac ...          SHAC, through the simulator's gradients: train.shac (--algo shac --help)

Both resolve their options, profile and ``--resume`` alike (:mod:`train.settings`), write a run
folder of the same files (``policy.zip`` and its data-only ``policy.npz``, ``run.json``, …) and keep
the policy best on the validation roads. Evaluate with ``python -m train.evaluate DIR/policy.zip``.
"""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--algo", default="ppo")
    if pre.parse_known_args(argv)[0].algo == "shac":  # the gradient trainer has its own options
        from .shac import main as trainer
    else:
        from .ppo import main as trainer
    return trainer(argv)


if __name__ == "__main__":
    sys.exit(main())
