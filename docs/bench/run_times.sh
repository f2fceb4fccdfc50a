#!/usr/bin/env bash
# The run times of docs/getting-started.md: each command in a new process, with an empty
# compilation cache, then again with the cache the first run filled.   bash docs/bench/run_times.sh
set -euo pipefail
cd "$(dirname "$0")/../.."
export VEHJAX_CACHE_DIR
VEHJAX_CACHE_DIR=$(mktemp -d)
commands=(
  "vehjax modes truck48"
  "vehjax simulate truck48 --road C --speed 60"
  "vehjax fit examples/sysid_truck48/truck48_guess.toml examples/sysid_truck48/measured.csv --free cab_*.stiffness.z --free cab_*.damping.z"
  "python -c \"import gymnasium as gym, numpy as np, envs; e = gym.make('CabRide-v0'); e.reset(seed=0); e.step(np.zeros(4, np.float32))\""
)
for pass in first second; do
  for cmd in "${commands[@]}"; do
    start=$(date +%s.%N)
    bash -c "$cmd" > /dev/null 2>&1
    echo "$pass run | $cmd | $(echo "$(date +%s.%N) - $start" | bc) s"
  done
done
rm -rf "$VEHJAX_CACHE_DIR"
