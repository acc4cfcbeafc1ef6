"""Where an MJX physics step of the Oli scene spends its time: each pipeline phase timed on its own.

``mjx.step`` = forward (position phase: kinematics, com, crb + factor_m, collision, make_constraint,
transmission; velocity phase: com_vel, passive, rne; actuation; acceleration; constraint solve) + Euler
integration. This script jits each phase separately, vmapped over ``--num-envs`` envs standing at the
default pose on a stairs tile, and times it on data that a full ``mjx.forward`` prepared, so every phase
sees realistic inputs (contacts active under the feet). Separate jits lose cross-phase fusion, so the
phases add up to a little more than the fused step, which is timed too.

    python bench/step_breakdown.py --num-envs 64                       # CPU (here)
    python bench/step_breakdown.py --num-envs 4096 --slot-counts 0 4 8  # GPU

Prints one markdown table per K (terrain slots): phase, ms per call, share of the phase sum.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import tyro
from mujoco import mjx

from gaphl.sim import scene
from gaphl.sim import terrain as T
from gaphl.sim.env import EnvConfig
from gaphl.sim.robot import constants as rc


@dataclasses.dataclass(frozen=True)
class Args:
    num_envs: int = 64
    """envs per call (vmapped)"""
    slot_counts: tuple[int, ...] = (0, EnvConfig.num_slots)
    """terrain slots K to break down (K = 0: the robot on the pit-floor plane only, floor colliding)"""
    repeats: int = 5
    """timed calls per phase (median reported)"""


def _phases(m):
    """name -> function(d) -> d, in pipeline order (mujoco.mjx 3.17 public API)."""
    def position_kinematics(d):
        return mjx.com_pos(m, mjx.kinematics(m, d))

    def mass_matrix(d):
        return mjx.factor_m(m, mjx.crb(m, d))

    def velocity(d):
        return mjx.rne(m, mjx.passive(m, mjx.com_vel(m, d)))

    def act_and_acc(d):
        return mjx.fwd_acceleration(m, mjx.fwd_actuation(m, d))

    return {
        "kinematics + com_pos": position_kinematics,
        "crb + factor_m (37 x 37 mass matrix)": mass_matrix,
        "collision (all candidate pairs)": lambda d: mjx.collision(m, d),
        "make_constraint (efc rows)": lambda d: mjx.make_constraint(m, d),
        "transmission": lambda d: mjx.transmission(m, d),
        "com_vel + passive + rne": velocity,
        "actuation + acceleration": act_and_acc,
        "solve (constraint solver)": lambda d: mjx.solve(m, d),
        "euler (integration)": lambda d: mjx.euler(m, d),
    }


def _time(fn, x, repeats: int) -> float:
    out = fn(x)
    jax.block_until_ready(out)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(x))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def breakdown(num_slots: int, args: Args) -> list[str]:
    floor = num_slots == 0 or EnvConfig.floor_collides
    mj_model, m = scene.load_scene(num_slots, floor_collides=floor)
    qadr = np.array([mj_model.jnt_qposadr[mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, n)]
                     for n in rc.JOINT_NAMES])
    n = args.num_envs
    types = jnp.full((n,), T.TERRAIN_TYPES.index("pyramid_stairs_up"))
    tiles = jax.vmap(T.generate_tile)(jax.random.split(jax.random.PRNGKey(0), n), types, jnp.full((n,), 5))

    # per-env slot boxes, chosen once; every timed function writes them into the model (4 small scatters,
    # as the env does each control step) so that the batched model never leaves the vmapped function
    if num_slots:
        slots = jax.jit(jax.vmap(lambda t: scene.select_slots(t, jnp.zeros((1, 2)), num_slots)))(tiles)
    else:
        slots = (jnp.zeros((n, 0, 3)), jnp.zeros((n, 0, 3)))

    def model_of(slot_pos, slot_size):
        return scene.apply_slots(m, slot_pos, slot_size) if num_slots else m

    def init(tile, slot_pos, slot_size):
        ground = T.terrain_height_at(tile, jnp.zeros(2)) if num_slots > 0 else T.PIT_FLOOR_Z_M
        qpos = jnp.asarray(mj_model.qpos0).at[2].set(ground + rc.STANDING_BASE_HEIGHT_M - 0.002)
        qpos = qpos.at[qadr].set(jnp.asarray(rc.DEFAULT_POSE_RAD))
        return mjx.forward(model_of(slot_pos, slot_size), mjx.make_data(m).replace(qpos=qpos))

    d = jax.jit(jax.vmap(init))(tiles, *slots)
    active = float(jnp.mean(jnp.sum(d._impl.contact.dist < 0, axis=-1)))
    rows = []
    for name in _phases(m):
        fn = jax.jit(jax.vmap(lambda dd, sp, ss, name=name: _phases(model_of(sp, ss))[name](dd)))
        rows.append((name, _time(lambda x, fn=fn: fn(x, *slots), d, args.repeats)))
    step = jax.jit(jax.vmap(lambda dd, sp, ss: mjx.step(model_of(sp, ss), dd)))
    t_step = _time(lambda x: step(x, *slots), d, args.repeats)
    total = sum(t for _, t in rows)
    ncon, nefc = int(d._impl.contact.dist.shape[1]), int(d._impl.efc_J.shape[1])
    out = [f"### K = {num_slots} slots ({'pit floor colliding' if floor else 'pit floor off'}): "
           f"{ncon} candidate contacts, {nefc} efc rows, {active:.1f} active contacts/env; {n} envs", "",
           "| phase | ms per call | share of the phase sum |", "|---|---|---|"]
    out += [f"| {name} | {1e3 * t:.2f} | {100 * t / total:.0f} % |" for name, t in rows]
    out += [f"| sum of the phases | {1e3 * total:.2f} | 100 % |",
            f"| fused `mjx.step` | {1e3 * t_step:.2f} | {100 * t_step / total:.0f} % of the sum |", ""]
    return out


def main(args: Args) -> None:
    dev = jax.devices()[0]
    print(f"Device: {dev.platform} {dev.device_kind}; jax {jax.__version__}, mujoco {mujoco.__version__}; "
          f"median of {args.repeats} calls, compile excluded.\n", flush=True)
    for k in args.slot_counts:
        print("\n".join(breakdown(k, args)), flush=True)


if __name__ == "__main__":
    main(tyro.cli(Args))
