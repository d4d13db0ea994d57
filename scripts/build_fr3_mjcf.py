"""Build the offline FR3 physics model for franka-sim from the URDF it ships, compiled by MuJoCo.

    .venv-franka-sim/bin/python scripts/build_fr3_mjcf.py OUT.xml

Run with the franka-sim environment's Python (it needs mujoco; phrilab never imports this).
franka-sim normally downloads a calibrated MJCF on first use; offline it reads `$FR3_MJCF`.
The shipped URDF names meshes of a package franka-sim does not ship, so its `<visual>` and
`<collision>` elements are removed (no contacts: the tests need none). Its joints then carry
only the URDF's damping (0.003) and friction (0.2), and no rotor inertia: franka-sim's joint
velocity servo (gain KV, explicit, 1 ms step) is then unstable on the light distal links. Each
joint gets the reflected rotor inertia (armature) KV * dt, which bounds the servo's per-step
gain by 1 (no overshoot), and a viscous damping of 1 N m s/rad (the Menagerie Franka value).
"""

from __future__ import annotations

import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
from franka_sim import mujoco_franka_sim

DT_S = 0.001  # franka-sim's physics step
DAMPING_NMS = 1.0


def build(out: Path) -> Path:
    urdf = Path(mujoco_franka_sim.__file__).parent / "models" / "fr3.urdf"
    tree = ET.parse(urdf)
    for link in tree.getroot().iter("link"):
        for child in [c for c in link if c.tag in ("visual", "collision")]:
            link.remove(child)
    with tempfile.TemporaryDirectory() as tmp:
        bare = Path(tmp) / "fr3-bare.urdf"
        tree.write(bare)
        spec = mujoco.MjSpec.from_file(str(bare))
    kv = mujoco_franka_sim.ARM_VELOCITY_KV
    arm = {f"joint{i}": i - 1 for i in range(1, 8)}
    seen = set()
    for joint in spec.joints:
        if joint.name in arm:
            joint.armature = float(kv[arm[joint.name]] * DT_S)
            joint.damping = DAMPING_NMS
            seen.add(joint.name)
    if seen != set(arm):
        raise SystemExit(f"build_fr3_mjcf: joints missing from the URDF: {sorted(set(arm) - seen)}")
    spec.compile()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = out.with_suffix(".tmp")
    tmp_out.write_text(spec.to_xml())
    tmp_out.replace(out)  # atomic: a half-written model is never read
    return out


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit("usage: build_fr3_mjcf.py OUT.xml")
    print(build(Path(sys.argv[1])))
