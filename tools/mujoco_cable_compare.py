#!/usr/bin/env python3
"""The peer comparison of the DLO world's rod: MuJoCo's cable (`composite type="cable"` with the
`mujoco.elasticity.cable` plugin; mujoco <= 3.17, 4.0 removed the composite) on the same heavy
cantilever as `sim/tests/dlo_physics.rs::a_large_deflection_matches_the_elastica`: the silicone
tube (EI = 5.1e-4 N m^2, rho*A = 0.0352 kg/m), 0.3 m free, 60 segments, h = 2 ms, gravity, no
contact. Prints the settled tip against the elastica (solved here by shooting, as the Rust test
does) and the time per mj_step. The Rust side's figures come from `cargo bench -p sim --bench
rod_step` and the test; run both back to back on the same machine.

    python3 -m venv /tmp/mj && /tmp/mj/bin/pip install mujoco==3.17.0
    /tmp/mj/bin/python tools/mujoco_cable_compare.py
"""

import math
import time

import mujoco
import numpy as np

EI = 5.1e-4
RHO_A = 0.0352
LENGTH = 0.3
SEGMENTS = 60
RADIUS = 0.004
H = 0.002


def elastica_tip(ei, w, length, n=20000):
    """EI th'' = -w (L - s) cos th, th(0) = 0, th'(L) = 0, by shooting with RK4."""

    def shoot(k0):
        ds = length / n
        y = np.array([0.0, k0, 0.0, 0.0])

        def f(s, y):
            return np.array([y[1], -w * (length - s) * math.cos(y[0]) / ei, math.cos(y[0]), -math.sin(y[0])])

        for i in range(n):
            s = i * ds
            k1 = f(s, y)
            k2 = f(s + ds / 2, y + ds / 2 * k1)
            k3 = f(s + ds / 2, y + ds / 2 * k2)
            k4 = f(s + ds, y + ds * k3)
            y = y + ds / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return y

    lo, hi = 0.0, w * length * length / ei
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if shoot(mid)[1] > 0:
            hi = mid
        else:
            lo = mid
    y = shoot(0.5 * (lo + hi))
    return y[2], y[3]


def model_xml():
    # The cable's bending modulus E from EI = E * pi r^4 / 4; twist modulus G = E / 3.
    inertia = math.pi * RADIUS**4 / 4
    young = EI / inertia
    seg = LENGTH / SEGMENTS
    mass = RHO_A * seg
    return f"""
<mujoco model="cantilever">
  <extension><plugin plugin="mujoco.elasticity.cable"/></extension>
  <option timestep="{H}" integrator="implicitfast"/>
  <worldbody>
    <composite type="cable" curve="s" count="{SEGMENTS + 1} 1 1" size="{LENGTH}" offset="0 0 1" initial="none">
      <plugin plugin="mujoco.elasticity.cable">
        <config key="twist" value="{young / 3}"/>
        <config key="bend" value="{young}"/>
      </plugin>
      <joint kind="main" damping="0.01"/>
      <geom type="capsule" size="{RADIUS}" mass="{mass}" contype="0" conaffinity="0"/>
    </composite>
  </worldbody>
</mujoco>
"""


def main():
    model = mujoco.MjModel.from_xml_string(model_xml())
    data = mujoco.MjData(model)
    last = model.nbody - 1
    seg = LENGTH / SEGMENTS
    mujoco.mj_forward(model, data)
    start = data.xpos[1].copy()
    # Settle for 30 s of simulated time.
    for _ in range(int(30 / H)):
        mujoco.mj_step(model, data)
    tip = data.xpos[last] + data.xmat[last].reshape(3, 3) @ np.array([seg, 0.0, 0.0])
    speed = np.abs(data.qvel).max()
    ex, ez = elastica_tip(EI, RHO_A * 9.81, LENGTH)
    gx, gz = tip[0] - start[0], tip[2] - start[2]
    err = math.hypot(gx - ex, gz - ez)
    # Time per step from rest, as the Rust bench times its steps.
    steps = 20000
    t0 = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    per_step = (time.perf_counter() - t0) / steps
    print(f"mujoco {mujoco.__version__}: {SEGMENTS} segments, {model.nbody - 1} bodies, {model.nv} dofs")
    print(f"elastica tip       ({ex:.4f}, {ez:.4f}) m")
    print(f"mujoco cable tip   ({gx:.4f}, {gz:.4f}) m: {err * 1000:.1f} mm from the elastica "
          f"({err / LENGTH * 100:.2f} % of the length), max joint speed {speed:.2e} rad/s after 30 s")
    print(f"mujoco cable step  {per_step * 1e6:.1f} us (mj_step, one thread)")


if __name__ == "__main__":
    main()
