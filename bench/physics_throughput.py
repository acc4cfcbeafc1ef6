"""MJX physics throughput of the Oli robot on box terrain: steps/s vs number of envs and terrain slots.

Each env stands on its own curriculum tile (types cycled over envs, hardest-but-one level). One control step
= select the K boxes nearest to the feet and base (``scene.select_slots``), write them into the model
(``scene.apply_slots``), then ``decimation`` MJX physics steps with the PD law holding the default pose.
Timing covers ``jit(vmap(scan(control step)))`` after a warm-up call (compile excluded).

Prints markdown tables (and writes them to ``--out`` if given):
  1. steps/s vs num_envs at the env's contact setup (``EnvConfig``: K = 4 slots, pit floor not colliding);
  2. per-slot cost at ``--slot-sweep-envs`` envs: K in ``--slot-sweep`` with the pit floor colliding (K = 0:
     the robot stands on the pit-floor plane only), plus the main setup with ``max_contact_points`` culling.
Each row also gives the static MJX contact count (all candidate contacts, the solver's size) and the mean
number of active contacts (dist < 0) per env.

    python bench/physics_throughput.py --num-envs 16 64 --slot-sweep 0 4 8 16      # CPU (here)
    python bench/physics_throughput.py --num-envs 1024 4096 8192 --slot-sweep-envs 4096 --control-steps 50
"""

from __future__ import annotations

import dataclasses
import os
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import tyro
from mujoco import mjx

from gaphl.core.fileio import write_text_atomic
from gaphl.sim import scene
from gaphl.sim import terrain as T
from gaphl.sim.env import EnvConfig
from gaphl.sim.robot import constants as rc
from gaphl.sim.robot import pd_torque


@dataclasses.dataclass(frozen=True)
class Args:
    num_envs: tuple[int, ...] = (16, 64)
    """env counts for the main table"""
    num_slots: int = EnvConfig.num_slots
    """terrain slots K for the main table (default: the env's)"""
    floor_collides: bool = EnvConfig.floor_collides
    """pit floor collides in the main table and the variant row (default: the env's)"""
    slot_sweep: tuple[int, ...] = (0, 4, 8, 16)
    """K values for the per-slot-cost table (empty: skip it); pit floor on (K = 0 stands on it)"""
    slot_sweep_envs: int = 16
    """env count of the per-slot-cost table"""
    variants: bool = True
    """add a row for K = num_slots (main-table floor setting) with max_contact_points culling"""
    max_contact_points: int = 16
    """culling value used by the max_contact_points variant row"""
    row_cuts: bool = True
    """the row-cut table at --slot-sweep-envs envs: each EnvConfig setting that removes constraint rows, on
    its own and together, on slots (K = num_slots) and on the plane-only flat model"""
    row_cut_labels: tuple[str, ...] = ()
    """only these rows of the row-cut table (labels of ROW_CUTS; empty: all)"""
    control_steps: int = 10
    """control steps per timed call"""
    repeats: int = 3
    """timed calls (best is reported)"""
    decimation: int = rc.DECIMATION
    """physics steps per control step"""
    level: int = T.NUM_LEVELS - 2
    """curriculum level of every env's tile"""
    out: str = ""
    """markdown file to write the tables to (written to a temp path, then renamed)"""


def _device_name() -> str:
    dev = jax.devices()[0]
    if dev.platform == "cpu":
        cpu = platform.processor() or "cpu"
        try:
            with open("/proc/cpuinfo") as f:
                for line in f:
                    if line.startswith("model name"):
                        cpu = line.split(":", 1)[1].strip()
                        break
        except OSError:
            pass
        return f"CPU: {cpu}, {os.cpu_count()} cores visible"
    return f"{dev.platform.upper()}: {dev.device_kind}"


UNLIMITED_UPPER = tuple(rc.JOINT_NAMES[i] for i in rc.HEAD_JOINT_IDS + rc.ARM_JOINT_IDS)
# label, scene kwargs (EnvConfig: leg_contact_condim, hard_joint_limits, ls_iterations, plane_only)
ROW_CUTS = (
    ("default", {}),
    ("leg_contact_condim=1", {"leg_condim": 1}),
    ("hard_joint_limits=legs_waist", {"unlimited_joints": UNLIMITED_UPPER}),
    ("ls_iterations=5", {"ls_iterations": 5}),
    ("condim 1 + legs_waist", {"leg_condim": 1, "unlimited_joints": UNLIMITED_UPPER}),
    ("condim 1 + legs_waist + ls 5",
     {"leg_condim": 1, "unlimited_joints": UNLIMITED_UPPER, "ls_iterations": 5}),
)


def measure(num_envs: int, num_slots: int, args: Args, floor_collides: bool = True,
            max_contact_points: int | None = None, scene_kw: dict | None = None, plane_only: bool = False,
            label: str = "") -> dict:
    scene_kw = dict(scene_kw or {})
    if plane_only:
        num_slots, floor_collides, scene_kw["floor_z_m"] = 0, True, 0.0
    mj_model, m = scene.load_scene(num_slots, floor_collides=floor_collides,
                                   max_contact_points=max_contact_points,
                                   **scene_kw)
    qadr = np.array([mj_model.jnt_qposadr[mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, n)]
                     for n in rc.JOINT_NAMES])
    vadr = np.array([mj_model.jnt_dofadr[mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_JOINT, n)]
                     for n in rc.JOINT_NAMES])
    foot_sites = np.array([mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_SITE, s) for s in rc.FOOT_SITES])
    default = jnp.asarray(rc.DEFAULT_POSE_RAD)
    kp, kd, tau_max = (jnp.asarray(x) for x in (rc.KP_NM_PER_RAD, rc.KD_NM_S_PER_RAD, rc.TORQUE_LIMIT_NM))

    types = jnp.arange(num_envs) % T.NUM_TERRAIN_TYPES
    keys = jax.random.split(jax.random.PRNGKey(0), num_envs)
    terrains = jax.vmap(T.generate_tile)(keys, types, jnp.full((num_envs,), args.level))

    def init(ter):
        d = mjx.make_data(m)
        ground = (T.terrain_height_at(ter, jnp.zeros(2)) if num_slots > 0
                  else scene_kw.get("floor_z_m", T.PIT_FLOOR_Z_M))
        qpos = jnp.asarray(mj_model.qpos0).at[2].set(ground + rc.STANDING_BASE_HEIGHT_M + 0.01)
        qpos = qpos.at[qadr].set(default)
        return mjx.forward(m, d.replace(qpos=qpos))

    def control_step(carry, _):
        ter, d = carry
        if num_slots > 0:
            query = jnp.concatenate([d.site_xpos[foot_sites, :2], d.qpos[None, :2]])
            m_env = scene.apply_slots(m, *scene.select_slots(ter, query, num_slots))
        else:
            m_env = m

        def physics_step(_, d):
            tau = pd_torque(d.qpos[qadr], d.qvel[vadr], default, kp, kd, tau_max)
            return mjx.step(m_env, d.replace(ctrl=tau))

        d = jax.lax.fori_loop(0, args.decimation, physics_step, d)
        active = jnp.sum(d._impl.contact.dist < 0)
        return (ter, d), active

    def rollout(ter, d):
        (_, d), active = jax.lax.scan(control_step, (ter, d), None, length=args.control_steps)
        return d, active

    run = jax.jit(jax.vmap(rollout))
    d0 = jax.jit(jax.vmap(init))(terrains)
    t0 = time.perf_counter()
    d, active = run(terrains, d0)
    jax.block_until_ready(d.qpos)
    compile_s = time.perf_counter() - t0
    best = np.inf
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        d, active = run(terrains, d)
        jax.block_until_ready(d.qpos)
        best = min(best, time.perf_counter() - t0)
    physics_steps = num_envs * args.control_steps * args.decimation
    base_z = np.asarray(d.qpos[:, 2])
    return {
        "num_envs": num_envs, "num_slots": num_slots, "floor_collides": floor_collides,
        "max_contact_points": max_contact_points, "label": label + (" (plane only)" if plane_only else ""),
        "physics_steps_per_s": physics_steps / best,
        "control_steps_per_s": physics_steps / args.decimation / best,
        "ncon_static": int(d0._impl.contact.dist.shape[1]), "nefc": int(d0._impl.efc_J.shape[1]),
        "active_contacts": float(np.mean(np.asarray(active))), "first_call_s": compile_s,
        "finite": bool(np.isfinite(base_z).all()),
    }


def _row(r: dict) -> str:
    variant = []
    if not r["floor_collides"]:
        variant.append("pit floor off")
    if r["max_contact_points"] is not None:
        variant.append(f"max_contact_points={r['max_contact_points']}")
    if r.get("label"):
        variant.append(r["label"])
    return (f"| {r['num_envs']} | {r['num_slots']} | {', '.join(variant) or '-'} | "
            f"{r['physics_steps_per_s']:,.0f} | {r['control_steps_per_s']:,.0f} | {r['ncon_static']} | "
            f"{r['nefc']} | {r['active_contacts']:.1f} | {r['first_call_s']:.0f} |")


HEADER = ("| envs | K slots | variant | physics steps/s | control steps/s | MJX contacts (static) "
          "| efc rows | active contacts/env | first call s (compile) "
          "|\n|---|---|---|---|---|---|---|---|---|")


def main(args: Args) -> str:
    lines = [f"Device: {_device_name()}; jax {jax.__version__}, mujoco {mujoco.__version__}; "
             f"dt {rc.PHYSICS_DT_S} s, decimation {args.decimation}, {args.control_steps} control "
             f"steps per call, best of {args.repeats}, level {args.level}, types cycled over envs.", "",
             "### Steps/s vs envs", "",
             HEADER]
    print("\n".join(lines), flush=True)
    for n in args.num_envs:
        lines.append(_row(measure(n, args.num_slots, args, floor_collides=args.floor_collides)))
        print(lines[-1], flush=True)
    if args.slot_sweep or args.variants:
        lines += ["", f"### Per-slot cost ({args.slot_sweep_envs} envs)", "", HEADER]
        print("\n".join(lines[-4:]), flush=True)
        for k in args.slot_sweep:
            lines.append(_row(measure(args.slot_sweep_envs, k, args)))
            print(lines[-1], flush=True)
        if args.variants:
            lines.append(_row(measure(args.slot_sweep_envs, args.num_slots, args,
                                      floor_collides=args.floor_collides,
                                      max_contact_points=args.max_contact_points)))
            print(lines[-1], flush=True)
    if args.row_cuts:
        lines += ["", f"### Row cuts ({args.slot_sweep_envs} envs; ratio = physics steps/s over the "
                      "first row of its "
                  "block)", "", HEADER.replace("| first call s (compile) |",
                                               "| first call s (compile) | ratio |")
                  .replace("|---|---|---|---|---|---|---|---|---|",
                           "|---|---|---|---|---|---|---|---|---|---|")]
        print("\n".join(lines[-4:]), flush=True)
        for plane in (False, True):
            base = None
            for label, kw in ROW_CUTS:
                if args.row_cut_labels and label not in args.row_cut_labels:
                    continue
                r = measure(args.slot_sweep_envs, args.num_slots, args, floor_collides=args.floor_collides,
                            scene_kw=kw, plane_only=plane, label=label)
                base = base or r["physics_steps_per_s"]
                lines.append(_row(r) + f" {r['physics_steps_per_s'] / base:.2f} |")
                print(lines[-1], flush=True)
    text = "\n".join(lines) + "\n"
    if args.out:
        write_text_atomic(args.out, text)
    return text


if __name__ == "__main__":
    main(tyro.cli(Args))
