"""CPU throughput of the env and of training, MJX against the native backend (results/bench/cpu.md, #31).

Sections (``--sections``; each prints its markdown table as it goes, ``--out`` writes them all):

- ``env``: env control steps/s (the whole ``GaphlEnv.step``: actions, physics, rewards, observations,
  resets) of a jitted 50-step scan with random actions, MJX vs native, on the plane model (walk_flat_v2) and
  on 4 terrain slots (walk_terrain_v2), at each ``--num-envs``; one row per env count, the ratio as ``12x``.
- ``jax``: the env's own JAX time per env step with the physics stubbed out (the backend returns its input),
  before (every env rebuilds a fresh episode every step and a select keeps the done ones, the old
  auto-reset) and after (``GaphlEnv._reset_done``: only the done envs).
- ``callback``: the cost of the native step's ordered ``io_callback`` per control step, out of the jitted
  scan and back (the alternative, a host loop around two jitted halves, pays two dispatches per step).
- ``eval``: stage 04's rollout of one cell (``gaphl.evaluation.rollout``, the program stage 04 runs) on each
  backend, with the privileged height map and through the depth camera and a U-Net.
- ``train``: stage 01's jitted PPO iteration (rollout + update) in env steps/s for both backends, with the
  default learner and with pipeline.yaml's ``cpu_native`` learner, split into the rollout (the same env
  steps under the policy's mean action, no update) and the update.

Run it on an idle machine (pause background jobs); the load average before and after goes into the header.

    python bench/cpu.py --out results/bench/cpu.md
    python bench/cpu.py --sections env --num-envs 16 64 256
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from gaphl.core.fileio import write_text_atomic
from gaphl.evaluation import protocol
from gaphl.evaluation import rollout as er
from gaphl.perception import camera, unet
from gaphl.rl import checkpoint, networks, ppo, recipes
from gaphl.rl.ppo import train
from gaphl.runner.config import load_pipeline, resolve_params, stage_inputs
from gaphl.sim import env as env_lib
from gaphl.sim import mirror, physics

ROOT = Path(__file__).resolve().parents[1]
MODELS = {"plane (walk_flat_v2)": "walk_flat_v2", "4 slots (walk_terrain_v2)": "walk_terrain_v2"}


@dataclasses.dataclass(frozen=True)
class Args:
    sections: tuple[str, ...] = ("env", "jax", "callback", "train")
    num_envs: tuple[int, ...] = (16, 64, 256)
    """env counts of the env section"""
    steps: int = 50
    """control steps per timed scan"""
    train_envs: int = 64
    train_iterations: int = 3
    """timed PPO iterations after two untimed ones (the compile)"""
    eval_policy: str = "checkpoints/walk_flat_student_h200/policies/sts"
    """the policy folder of the eval section"""
    eval_rollouts: int = 64
    eval_seconds: tuple[float, ...] = (12.0, 2.0)
    """simulated seconds of the eval section's rollouts: privileged, through the camera (the MJX camera cell
    is timed over a shorter rollout and scaled to the scenario's 12 s: rollout time is linear in steps)"""
    out: str = ""


def timed_scan(env, n: int, steps: int, reps: int = 2) -> float:
    """Env steps/s of a jitted ``steps``-step scan of ``env.step`` with random actions (after one untimed
    call)."""
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), n))

    @jax.jit
    def roll(state, key):
        def body(s, k):
            return env.step(s, 0.3 * jax.random.normal(k, (n, env.action_size))), None
        return jax.lax.scan(body, state, jax.random.split(key, steps))[0]

    state = roll(state, jax.random.PRNGKey(1))
    jax.block_until_ready(state.reward)
    t0 = time.perf_counter()
    for r in range(reps):
        state = roll(state, jax.random.PRNGKey(2 + r))
    jax.block_until_ready(state.reward)
    return n * steps * reps / (time.perf_counter() - t0)


def section_env(args: Args) -> list[str]:
    lines = ["| model | envs | MJX env steps/s | native env steps/s | native / MJX |",
             "|---|---|---|---|---|"]
    for label, recipe in MODELS.items():
        for n in args.num_envs:
            r = {b: timed_scan(env_lib.GaphlEnv(recipes.get(recipe).env, backend=b), n, args.steps)
                 for b in ("mjx", "native")}
            lines.append(f"| {label} | {n} | {r['mjx']:,.0f} | {r['native']:,.0f} | "
                         f"{r['native'] / r['mjx']:.1f}x |")
            print(lines[-1], flush=True)
    return lines


class _NoPhysics:
    """A stand-in backend that returns its input: what is left is the env's own JAX code."""

    name = "none"

    def step(self, inp: physics.PhysicsInput) -> physics.PhysicsOutput:
        zeros = jnp.zeros_like(inp.q_target)
        return physics.PhysicsOutput(inp.data, zeros, zeros)


class _ResetAllEnv(env_lib.GaphlEnv):
    """The old auto-reset: a fresh episode for every env at every step, a select keeps the done ones."""

    def _reset_done(self, stepped, k_reset, k_level):
        fresh = jax.vmap(self._restart)(stepped, k_reset, k_level)
        done = stepped.done > 0
        return jax.tree_util.tree_map(
            lambda a, b: jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b), fresh, stepped)


def section_jax(args: Args) -> list[str]:
    lines = ["| env JAX code, physics stubbed (plane, 64 envs) | µs per env step |", "|---|---|"]
    for label, cls in (("before: every env rebuilds an episode every step", _ResetAllEnv),
                       ("after: only the done envs (`_reset_done`)", env_lib.GaphlEnv)):
        env = cls(recipes.get("walk_flat_v2").env)
        env.physics = _NoPhysics()
        lines.append(f"| {label} | {1e6 / timed_scan(env, 64, args.steps):.1f} |")
        print(lines[-1], flush=True)
    return lines


def cpu_learner() -> tuple[dict, dict]:
    """(PPOConfig fields, NetworkConfig fields) of pipeline.yaml's cpu_native profile."""
    pipeline = load_pipeline(ROOT / "pipeline.yaml")
    params = stage_inputs(resolve_params(pipeline, pipeline.stage("01_train_teacher_student"), "cpu_native"))
    ppo_kw = {k[4:]: v for k, v in params.items() if k.startswith("ppo.") and k[4:] in
              ("num_epochs", "num_minibatches", "mirror_loss_weight")}
    net_kw = {k[8:]: tuple(v) for k, v in params.items() if k.startswith("network.")}
    return ppo_kw, net_kw


def train_case(backend: str, learner: str, args: Args) -> dict:
    recipe = recipes.get("walk_flat_v2")
    env = env_lib.GaphlEnv(recipe.env, backend=backend)
    ppo_kw, net_kw = cpu_learner() if learner == "cpu_native" else ({}, {})
    cfg = recipes.apply(recipe, "ppo", ppo.PPOConfig(num_envs=args.train_envs, **ppo_kw), ppo.PPOConfig())
    net = recipes.apply(recipe, "network", networks.NetworkConfig(**net_kw), networks.NetworkConfig())
    state = ppo.init_training_state(env, cfg, net, jax.random.PRNGKey(0))
    it = jax.jit(ppo.make_train_iteration(env, cfg, net, mirror.mirror_obs, mirror.mirror_action),
                 donate_argnums=0)
    for _ in range(2):
        state, m = it(state)
        jax.block_until_ready(m["kl"])
    t0 = time.perf_counter()
    for _ in range(args.train_iterations):
        state, m = it(state)
    jax.block_until_ready(m["kl"])
    iteration_s = (time.perf_counter() - t0) / args.train_iterations

    n = args.train_envs
    zeros, teacher = jnp.zeros(n), jnp.zeros(n, bool)

    @jax.jit
    def rollout(params, normalizer, env_state, key):  # the rollout alone: same env, same policy
        out = train.rollout(env, cfg, net, params, normalizer, env_state, zeros, zeros, teacher, key)
        return out.env_state

    key = jax.random.PRNGKey(5)
    es = rollout(state.params, state.normalizer, state.env_state, key)
    jax.block_until_ready(es.reward)
    t0 = time.perf_counter()
    for _ in range(args.train_iterations):
        es = rollout(state.params, state.normalizer, es, key)
    jax.block_until_ready(es.reward)
    rollout_s = (time.perf_counter() - t0) / args.train_iterations
    steps = args.train_envs * cfg.unroll_length
    return {"steps_per_s": steps / iteration_s, "iteration_s": iteration_s, "rollout_s": rollout_s,
            "update_s": max(0.0, iteration_s - rollout_s)}


def section_train(args: Args) -> list[str]:
    lines = ["| backend | learner | training env steps/s | iteration s | rollout s | update s |",
             "|---|---|---|---|---|---|"]
    for backend in ("mjx", "native"):
        for learner in ("default", "cpu_native"):
            r = train_case(backend, learner, args)
            lines.append(f"| {backend} | {learner} | {r['steps_per_s']:,.0f} | {r['iteration_s']:.3f} | "
                         f"{r['rollout_s']:.3f} | {r['update_s']:.3f} |")
            print(lines[-1], flush=True)
    return lines


def header(args: Args) -> list[str]:
    sha = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                         text=True).stdout.strip()
    return [f"Machine: {os.cpu_count()} CPU cores, jax {jax.__version__} on {jax.devices()[0].platform}; "
            f"commit {sha}; load average at start {os.getloadavg()[0]:.2f}; "
            f"`python bench/cpu.py --sections {' '.join(args.sections)}`", ""]


def section_callback(args: Args) -> list[str]:
    """What the native step pays for leaving XLA: an ordered ``io_callback`` per control step inside the
    jitted scan, carrying a (64, 38) and a (64, 37) array out and back, against the same scan without it."""
    from jax.experimental import io_callback

    q, v = jnp.zeros((64, 38)), jnp.zeros((64, 37))

    def host(q, v):
        return q + 1.0, v

    def scan(use_callback: bool):
        @jax.jit
        def run(q, v):
            def body(c, _):
                q, v = c
                if use_callback:
                    q, v = io_callback(host, (jax.ShapeDtypeStruct(q.shape, q.dtype),
                                              jax.ShapeDtypeStruct(v.shape, v.dtype)), q, v, ordered=True)
                else:
                    q = q + 1.0
                return (q, v), None
            return jax.lax.scan(body, (q, v), None, length=1000)[0]
        jax.block_until_ready(run(q, v))
        t0 = time.perf_counter()
        jax.block_until_ready(run(q, v))
        return (time.perf_counter() - t0) / 1000 * 1e6

    with_cb, without = scan(True), scan(False)
    return ["| per control step (1000-step jitted scan) | µs |", "|---|---|",
            f"| ordered io_callback out to numpy and back | {with_cb:.1f} |",
            f"| the same scan without it | {without:.1f} |"]


def eval_cell_s(backend: str, use_unet: bool, args: Args, seconds: float) -> tuple[float, float]:
    """(first call incl. compile, second call) seconds of stage 04's rollout of one cell: the teacher (or,
    with the U-Net, the student through depth camera -> U-Net) of ``--eval-policy`` on ``flat_forward_0.5``,
    ``--eval-rollouts`` envs for ``seconds`` of simulated time."""
    policy = checkpoint.load_policy(Path(args.eval_policy))
    scenario = next(s for s in protocol.FLAT_SCENARIOS if s.name == "flat_forward_0.5")
    ctrl_dt = env_lib.default_config().ctrl_dt_s
    batch = er.scenario_batch([scenario], args.eval_rollouts, 6, np.random.default_rng(0), seconds, ctrl_dt)
    unet_apply = unet_params = None
    if use_unet:
        net = unet.UNetConfig()
        unet_apply = unet.make_apply_fn(net)
        unet_params = unet.init_params(net, jax.random.PRNGKey(0))
    keys = jax.random.split(jax.random.PRNGKey(0), batch.num_envs)
    rollouts = er.Rollouts(unet_apply, unet_params, batch, keys, jax.random.PRNGKey(1))
    (env, rig), = er.policy_envs({"sts": policy}, camera.CameraConfig(), backend).values()
    actor = "student" if use_unet else "teacher"
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        rollouts.run(env, rig, policy, actor, use_unet, actor)
        times.append(time.perf_counter() - t0)
    return times[0], times[1]


def section_eval(args: Args) -> list[str]:
    lines = [f"| stage 04 cell ({args.eval_rollouts} rollouts of flat_forward_0.5) | backend | simulated s | "
             "first call (compile + run) s | run s | run s per 12 s cell |", "|---|---|---|---|---|---|"]
    cases = (("teacher, privileged height map", False),
             ("student through depth camera -> U-Net (untrained weights)", True))
    for (label, use_unet), seconds in zip(cases, args.eval_seconds, strict=True):
        for backend in ("mjx", "native"):
            first, run = eval_cell_s(backend, use_unet, args, seconds)
            lines.append(f"| {label} | {backend} | {seconds:g} | {first:.1f} | {run:.1f} | "
                         f"{run * 12.0 / seconds:.1f} |")
            print(lines[-1], flush=True)
    return lines


SECTIONS = {"env": section_env, "jax": section_jax, "train": section_train, "callback": section_callback,
            "eval": section_eval}


def main(args: Args) -> str:
    lines = header(args)
    print("\n".join(lines), flush=True)
    for name in args.sections:
        lines += [f"### {name}", "", *SECTIONS[name](args), ""]
    lines.append(f"Load average at the end: {os.getloadavg()[0]:.2f}")
    text = "\n".join(lines) + "\n"
    if args.out:
        write_text_atomic(args.out, text)
    return text


if __name__ == "__main__":
    main(tyro.cli(Args))
