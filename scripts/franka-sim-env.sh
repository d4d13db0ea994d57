#!/usr/bin/env bash
# The test robot: franka-sim (a MuJoCo server speaking libfranka's network protocol) in its own
# virtual environment, pinned, from the package registry, with the offline FR3 model built by
# scripts/build_fr3_mjcf.py. Idempotent and fast when present (a stamp records the pins).
#
#     bash scripts/franka-sim-env.sh [DIR]      # DIR: default .venv-franka-sim beside this repo
#
# franka-sim pins numpy 1.26 and mujoco < 3.3, so it cannot share phrilab's environment;
# phrilab never imports it, it starts it as a process (tests/franka_sim.py). The model is
# DIR/fr3.xml; point $FR3_MJCF at it (the tests do).
set -euo pipefail
here="$(cd "$(dirname "$0")/.." && pwd)"
dir="${1:-${PHRILAB_FRANKA_SIM_VENV:-$here/.venv-franka-sim}}"
python="${PYTHON:-python3.11}"
reqs="$here/scripts/franka-sim-requirements.txt"
stamp="$dir/.phrilab-franka-sim"
want="$(cat "$reqs" "$here/scripts/build_fr3_mjcf.py" | sha256sum | cut -c1-16)"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -f "$dir/fr3.xml" ]; then
    exit 0
fi
echo "franka-sim environment: $dir (franka-sim 1.1.7, $reqs)"
[ -x "$dir/bin/python" ] || "$python" -m venv "$dir"
"$dir/bin/python" -m pip install -q --disable-pip-version-check -r "$reqs" \
    2> >(grep -v "^WARNING: Location" >&2)
"$dir/bin/python" "$here/scripts/build_fr3_mjcf.py" "$dir/fr3.xml" >/dev/null
echo "$want" > "$stamp"
