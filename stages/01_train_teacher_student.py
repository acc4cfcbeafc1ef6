"""Stage 01: Successive Teacher-Student PPO and the paper's baselines (paper Sec. III-C/D, Algorithm 1).

Inputs:  none (the env is built from ``gaphl.sim.env``; ``--env-factory module:function`` swaps it, e.g.
         tests).
Outputs (under ``--out-dir``; the same bytes for the same inputs and seed, however many devices ran them):
  ``policies/<method>/``        self-describing policy folder (``gaphl.rl.checkpoint.load_policy``): student
                                (deployable) and, except for `baseline`, teacher
  ``curves/<method>/``          ``metrics.jsonl`` (one line per iteration), ``report.html`` (a self-contained
                                dashboard)
  ``curves/*.png``, ``config.json``, ``metrics.json``  reward and terrain level per method; Args; summary
  ``run_info/``                 what differs between runs, outside the cached outputs:
                                ``<method>/timings.jsonl``
                                (wall time, env steps/s, compile time), ``<method>/tb`` (TensorBoard),
                                ``<method>/report.html`` (the live dashboard with steps/s and ETA),
                                ``summary.json`` (device, wall time, steps/s per method)
Training checkpoints go to ``--checkpoint-dir`` (default ``<out-dir>/checkpoints``; give a persistent
folder to continue a run across calls with ``--resume``). With ``--max-minutes`` the stage stops at a
checkpoint once the budget is spent, writes what it has (``"complete": false``) and exits with code 75
(EX_TEMPFAIL) so the runner does not cache a partial result; call again with ``--resume``.

Devices (README "Multiple GPUs"): with several local devices and several methods, the methods run at once, one
child process per device (``CUDA_VISIBLE_DEVICES``), each writing its own method's outputs; with one device
they run one after another. ``--devices-per-method N`` trains each method data parallel over N devices
(``gaphl.rl.parallel``); the pipeline runner never passes it. ``JAX_COORDINATOR_ADDRESS`` set: the stage calls
``jax.distributed.initialize()`` first (multi-host; one method at a time over all hosts' devices).
"""
from __future__ import annotations

# isort: off
import gaphl.core.quiet_mjx  # noqa: F401  (first: drops mujoco.mjx's "Failed to import warp" lines)
# isort: on

import dataclasses
import functools
import os
import shutil
import time
from pathlib import Path
from typing import Literal

from gaphl.core import compile_cache
from gaphl.core import stage_io as sio
from gaphl.core.fileio import write_json_atomic
from gaphl.rl import networks, parallel, ppo, trainer
from gaphl.rl import training_run as run


@dataclasses.dataclass(frozen=True)
class Args:
    out_dir: Path
    """Output folder (the runner's temp dir)."""
    recipe: str = "paper"
    """Training recipe (gaphl.rl.recipes): paper (the paper's Table rewards as printed), walk_flat (walking on
    a plane), walk_terrain (climbing; start it with --init-from the walk_flat checkpoint dir)."""
    init_from: Path | None = None
    """Start each method from the newest checkpoint in <init-from>/<method> (networks, optimizers, normalizer,
    curriculum progress, iteration and step counts) on a fresh env of this recipe; e.g. walk_terrain from
    walk_flat. That checkpoint dir's recipe.json names the env it was trained in."""
    init_from_policy: Path | None = None
    """Warm start each method from <init-from-policy>/<method> (a policy folder: networks, normalizer,
    iteration and env-step counts; fresh optimizers and curricula) when no checkpoint is there to resume."""
    methods: tuple[str, ...] = ("sts", "cts", "baseline", "sts_nogait")
    """Methods to train, any of sts, cts, baseline, sts_nogait (one policy folder each)."""
    seed: int = 0
    """RNG seed (the same for every method)."""
    num_iterations: int = 8000
    """PPO iterations per method."""
    ppo: ppo.PPOConfig = ppo.PPOConfig()
    """The trainer (gaphl.rl.ppo.PPOConfig): ``--ppo.num-envs`` (all devices of a method together),
    ``--ppo.learning-rate``, ``--ppo.gate-start-iteration`` ...; ``method`` is set per --methods entry. The
    recipe fixes some fields and refuses a flag that contradicts them (gaphl.rl.recipes.apply)."""
    network: networks.NetworkConfig = networks.NetworkConfig()
    """The networks' layer sizes and initial noise (gaphl.rl.networks.NetworkConfig): ``--network.head-hidden
    512 256`` ...; the recipe fixes some fields, as for ``--ppo``."""
    checkpoint_every: int = 500
    """Save a training checkpoint every this many iterations (and at the end)."""
    checkpoint_dir: Path | None = None
    """Training checkpoints (per method subfolder); default <out-dir>/checkpoints."""
    resume: bool = False
    """Continue each method from its newest checkpoint in --checkpoint-dir."""
    max_minutes: float = 0.0
    """Stop cleanly at a checkpoint after this many minutes of training (0: no limit)."""
    log_every: int = 10
    """Print a progress line every this many iterations."""
    backend: Literal["mjx", "native"] = "mjx"
    """The env's physics (gaphl.sim.physics): mjx (MJX on any JAX device; the GPU path) or native (MuJoCo's
    own mujoco.batch on the host CPU's threads: results/bench/cpu.md). The policy folder is the same for
    both."""
    native_threads: int = 0
    """Threads of the native backend's mujoco.batch (0: all CPUs)."""
    env_factory: str = ""
    """'' = GaphlEnv (gaphl.rl.trainer.gaphl_env); else 'module:function' returning (batched env,
    mirror_obs_fn, mirror_action_fn), called as f(num_envs=, gait_action_enabled=, gait_clock_enabled=)
    (tests' fake env)."""
    devices_per_method: int = 1
    """Devices each method trains on, data parallel (gaphl.rl.parallel; must divide ppo.num_envs). Not a
    pipeline param:
    N > 1 draws other minibatches (the same curve within seed noise, not the same bytes), so the runner's
    cached artifacts are always N = 1; use it in direct calls (README "Multiple GPUs")."""
    concurrent_methods: bool = True
    """With at least 2 x devices-per-method local devices, train the methods at once, one child process per
    device group (the same outputs as one after another); --no-concurrent-methods: one after another."""
    worker: bool = False
    """Internal (set by a concurrent parent for its children): train only --methods' one method and write its
    policy, curves and run_info/<method>/summary.json, not config.json, metrics.json or the figures."""


child_argv = functools.partial(run.child_argv, script=Path(__file__))


def main(args: Args) -> int:
    parallel.maybe_initialize_distributed()
    compile_cache.enable()
    out_dir = args.out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_root = Path(args.checkpoint_dir or out_dir / "checkpoints")
    if not args.worker:
        write_json_atomic(out_dir / "config.json", dataclasses.asdict(args))
    t_start = time.time()
    groups = []
    if args.concurrent_methods and not args.worker and len(
        args.methods) > 1 and "JAX_COORDINATOR_ADDRESS" not in os.environ:
        groups = parallel.device_groups(*parallel.probe_local_devices(), args.devices_per_method,
                                        dict(os.environ))
    if groups:  # several methods at once: one child process per device group (gaphl.rl.parallel)
        commands = {m: child_argv(args, m, ckpt_root) for m in args.methods}
        results = run.run_concurrently(commands, out_dir, groups, args.devices_per_method)
    else:
        factory = run.load_factory(args.env_factory, trainer.gaphl_env)
        net_cfg = run.network_config(args.network, args.recipe)
        results = {}
        for method in args.methods:  # ALGO LOGIC: the library runner trains one method
            ckpt_dir = ckpt_root / method
            start = run.choose_start(ckpt_dir, args.resume, args.init_from, args.init_from_policy, method)
            results[method] = trainer.learn(
                method, run.ppo_config(args.ppo, args.recipe, method), net_cfg, factory=factory,
                recipe=args.recipe,
                seed=args.seed, num_iterations=args.num_iterations, out_dir=out_dir, ckpt_dir=ckpt_dir,
                start=start,
                checkpoint_every=args.checkpoint_every, log_every=args.log_every,
                max_minutes=args.max_minutes,
                devices_per_method=args.devices_per_method, custom_env=bool(args.env_factory),
                t_start=t_start, backend=args.backend,
                native_threads=args.native_threads)
            if args.worker:
                write_json_atomic(sio.run_info_dir(out_dir) / method / "summary.json", results[method])
            if results[method]["stopped_early"]:
                break
    complete = all(not r["stopped_early"] for r in results.values()) and set(results) == set(args.methods)
    if args.worker:
        return 0 if complete else run.EXIT_STOPPED_EARLY

    curves_dir = out_dir / "curves"
    curves_dir.mkdir(exist_ok=True)
    run.plot_curves(curves_dir, {m: run.read_jsonl(curves_dir / m / "metrics.jsonl") for m in results})
    if args.checkpoint_dir is None and complete:
        shutil.rmtree(ckpt_root, ignore_errors=True)  # not a declared output; only needed to resume
    write_json_atomic(out_dir / "metrics.json",
                      {"methods": {m: r["summary"] for m, r in results.items()}, "complete": complete})
    write_json_atomic(sio.run_info_dir(out_dir) / "summary.json",
                      {"wall_s": time.time() - t_start, "concurrent_device_groups": len(groups),
                       "devices_per_method": args.devices_per_method,
                       "methods": {m: r["timing"] for m, r in results.items()}})
    return 0 if complete else run.EXIT_STOPPED_EARLY


if __name__ == "__main__":
    sio.run(main, Args)
