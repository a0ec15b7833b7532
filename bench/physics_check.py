"""MJX physics on this device against MuJoCo's own CPU step, at two matmul precisions.

Rollouts of random joint-velocity commands from random poses near home, each run by `mjx.step`
on the default device (vmapped over the rollouts) and by `mujoco.mj_step` on the CPU from the
same float32 state. Printed per precision: the largest joint-angle and site-position error
after 1, 2 and 5 s (100, 200 and 500 physics steps), over every rollout. On Ampere and newer
GPUs, XLA runs float32 matrix products at TF32 (a 10-bit mantissa) unless
`jax.default_matmul_precision` asks for more; "highest" is plain float32. On a CPU both rows
are float32; tests/test_env.py holds one such rollout to 1e-4 rad.

    python bench/physics_check.py                        # GPU
    python bench/physics_check.py --rollouts 4 --steps 100   # a CPU check of the script
"""

from __future__ import annotations

import argparse

import jax
import mujoco
import numpy as np
from mujoco import mjx

from mjx_reach.env import EnvConfig, load_model

HORIZONS = (100, 200, 500)  # physics steps at which errors are printed


def mjx_rollouts(mx: mjx.Model, q0: np.ndarray, ctrls: np.ndarray, precision: str):
    """(qpos (B, T, nq), site_xpos (B, T, ns, 3)) of `mjx.step` on the default device."""

    def one(q, cs):
        def body(d, ctrl):
            d = mjx.step(mx, d.replace(ctrl=ctrl))
            return d, (d.qpos, d.site_xpos)

        return jax.lax.scan(body, mjx.make_data(mx).replace(qpos=q), cs)[1]

    with jax.default_matmul_precision(precision):
        run = jax.jit(jax.vmap(one))
        return jax.device_get(run(q0, ctrls))


def mujoco_rollouts(m: mujoco.MjModel, q0: np.ndarray, ctrls: np.ndarray):
    """The same rollouts by `mujoco.mj_step` (float64) on the CPU."""
    qpos, sites = [], []
    d = mujoco.MjData(m)
    for q, cs in zip(q0, ctrls, strict=True):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = q
        qs, ss = [], []
        for ctrl in cs:
            d.ctrl[:] = ctrl
            mujoco.mj_step(m, d)
            qs.append(d.qpos.copy())
            ss.append(d.site_xpos.copy())
        qpos.append(qs)
        sites.append(ss)
    return np.asarray(qpos), np.asarray(sites)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=64)
    parser.add_argument("--steps", type=int, default=max(HORIZONS), help="physics steps each")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    m = load_model()
    mx = mjx.put_model(m)
    rng = np.random.default_rng(args.seed)
    home = np.asarray(EnvConfig().home_qpos)
    q0 = (home + rng.uniform(-0.3, 0.3, (args.rollouts, m.nq))).astype(np.float32)
    limits = m.actuator_ctrlrange[:, 1]
    ctrls = (rng.uniform(-1.0, 1.0, (args.rollouts, args.steps, m.nu)) * limits).astype(np.float32)
    ref_q, ref_s = mujoco_rollouts(m, q0, ctrls)
    moved = np.abs(ref_q - q0[:, None]).max()

    device = jax.devices()[0]
    print(
        f"jax {jax.__version__} on {device.platform} ({device.device_kind}), mujoco "
        f"{mujoco.__version__}: {args.rollouts} rollouts of {args.steps} physics steps "
        f"({args.steps * m.opt.timestep:g} s); the joints moved up to {moved:.2f} rad"
    )
    horizons = [h for h in HORIZONS if h <= args.steps] or [args.steps]
    for precision in ("default", "highest"):
        q, s = mjx_rollouts(mx, q0, ctrls, precision)
        errors = []
        for h in horizons:
            dq = np.abs(q[:, :h] - ref_q[:, :h]).max()
            ds = np.linalg.norm(s[:, :h] - ref_s[:, :h], axis=-1).max()
            errors.append(f"{h * m.opt.timestep:g} s: qpos {dq:.2e} rad, sites {ds:.2e} m")
        print(f"  matmul precision {precision:<8} " + "; ".join(errors), flush=True)


if __name__ == "__main__":
    main()
