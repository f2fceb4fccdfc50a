#!/usr/bin/env bash
# The system-identification example (docs/sysid.md): remakes measured.csv, truck48_guess.toml and
# docs/img/sysid_fit.png. Run from anywhere; needs `pip install -e ".[plot]"`.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
cd "$here"

# 1. "Measurements": 20 s of truck48 without its bump stops (truck48_linear.toml) on an ISO 8608 class-C road at 60 km/h, the driver's seat and
#    the four cab mount points (vertical acceleration), white noise of 5 % of each channel's r.m.s.
#    (SNR = 20 log10(20) = 26.0206 dB).
vehjax simulate truck48_linear.toml --road C --speed 60 --duration 20 --seed 1 --noise 26.0206 \
    --outputs driver_seat.az,cab_at_FL.az,cab_at_FR.az,cab_at_RL.az,cab_at_RR.az --out measured.csv

# 2. The model file to fit: truck48 with the cab mounts' vertical stiffness and damping 50 % off.
python make_guess.py

# 3. The fit (eight parameters), the fitted model file and the plot of measured vs fitted.
out="${TMPDIR:-/tmp}"
vehjax fit truck48_guess.toml measured.csv --free 'cab_*.stiffness.z' --free 'cab_*.damping.z' \
    --out "$out/truck48_fitted.toml" --plot ../../docs/img/sysid_fit.png
