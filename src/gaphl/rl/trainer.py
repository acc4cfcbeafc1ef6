"""Stage 01's training loop, the library runner (rsl_rl ``OnPolicyRunner.learn``, mjlab ``scripts/train.py``).

:func:`learn` trains one method on this process's devices: env build, start (fresh, resume, transfer, warm
start), the compiled PPO iteration (``gaphl.rl.ppo``, over devices: ``gaphl.rl.parallel``), then one loop of
iterations with its progress line, run log, TensorBoard, live dashboard, divergence stop, checkpoints and the
``--max-minutes`` budget; at the end the method's policy folder and curves. The bookkeeping it calls is
``gaphl.rl.training_run``; the stage (stages/01_train_teacher_student.py) only parses its Args, calls this
once per method (or starts the methods' child processes) and writes the run's summary.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax

from gaphl.core import compile_cache
from gaphl.core import stage_io as sio
from gaphl.core.fileio import write_json_atomic
from gaphl.rl import checkpoint, networks, parallel, ppo, recipes
from gaphl.rl import training_run as run

EnvFactory = Callable[..., tuple[Any, ppo.MirrorObsFn, ppo.MirrorActionFn]]
"""``f(num_envs=, gait_action_enabled=, gait_clock_enabled=, recipe=, backend=) -> (batched env,
mirror_obs_fn, mirror_action_fn)``: :func:`gaphl_env`, or a test's fake env (stage 01's ``--env-factory``)."""


def gaphl_env(num_envs: int, gait_action_enabled: bool, gait_clock_enabled: bool, recipe: str = "paper",
              backend: str = "mjx", native_threads: int = 0):
    """GaphlEnv with the recipe's config (gait flags for `sts_nogait`) on the physics ``backend``
    (``gaphl.sim.physics.BACKENDS``; ``native_threads`` for "native") and gaphl.sim.mirror's maps."""
    from gaphl.sim import env as env_lib
    from gaphl.sim import mirror

    del num_envs  # GaphlEnv vmaps itself over the batch of reset keys
    env_cfg = dataclasses.replace(recipes.get(recipe).env, gait_action_enabled=gait_action_enabled,
                                  gait_clock_enabled=gait_clock_enabled)
    env = env_lib.GaphlEnv(env_cfg, backend=backend, native_threads=native_threads)
    return env, mirror.mirror_obs, mirror.mirror_action


def learn(method: str, ppo_cfg: ppo.PPOConfig, net_cfg: networks.NetworkConfig, *, factory: EnvFactory,
          recipe: str,
          seed: int, num_iterations: int, out_dir: Path, ckpt_dir: Path, start: tuple[str, Path | None],
          checkpoint_every: int, log_every: int, max_minutes: float = 0.0, devices_per_method: int = 1,
          custom_env: bool = False, t_start: float | None = None, backend: str = "mjx",
          native_threads: int = 0) -> dict:
    """Train ``method`` and write ``<out_dir>/policies/<method>``, ``<out_dir>/curves/<method>`` and
    ``run_info/<method>``; returns {"summary", "timing", "stopped_early"} (``training_run.method_result``).

    ``ppo_cfg`` is this method's config (``training_run.ppo_config``); ``start`` is
    ``training_run.choose_start``'s choice. The loop runs up to ``num_iterations`` (a resumed run continues to
    that count), prints a progress line every ``log_every`` iterations, checkpoints into ``ckpt_dir`` every
    ``checkpoint_every`` (and at the end; ``recipe.json`` beside them names the env) and stops at a checkpoint
    once ``max_minutes`` (> 0) have passed since ``t_start`` (default: now; the wall times count from it too).
    ``backend``: the env's physics (``gaphl.sim.physics.BACKENDS``; "native" steps on the host CPU).
    """
    t_start = time.time() if t_start is None else t_start
    curves_dir, info_dir = out_dir / "curves" / method, sio.run_info_dir(out_dir) / method
    gait = method != "sts_nogait"
    devices = run.method_devices(devices_per_method)
    platform = devices[0].platform
    print(run.setup_line(method, ppo_cfg.num_envs, len(devices), platform, custom_env,
                         compile_cache.cache_dir()),
          flush=True)
    t_setup = time.time()
    env, mirror_obs_fn, mirror_action_fn = factory(num_envs=ppo_cfg.num_envs, gait_action_enabled=gait,
                                                   gait_clock_enabled=gait, recipe=recipe,
                                                   **run.backend_kwargs(backend, native_threads))
    dp = parallel.DataParallel(env, ppo_cfg, net_cfg, mirror_obs_fn, mirror_action_fn, devices=devices)

    # ---- init, resume or warm start
    state = ppo.init_training_state(env, ppo_cfg, net_cfg, jax.random.PRNGKey(seed))
    state = run.start_state(state, method, *start, env=env)
    env_cfg = run.method_env_config(recipe, method)
    env_cfg_dict = recipes.env_config_to_dict(env_cfg)
    write_json_atomic(ckpt_dir / "recipe.json", {"recipe": recipe, "env": env_cfg_dict})
    start_it = int(state.iteration)
    state = dp.place(state)

    # ALGO LOGIC: one jitted PPO iteration (rollout -> GAE -> epochs x minibatches),
    # compiled ahead of the loop
    setup = {"env_setup_s": time.time() - t_setup}
    print(f"[{method}] env built and reset in {setup['env_setup_s']:.1f} s; compiling the training step for "
          f"{ppo_cfg.num_envs} envs on {len(devices)} {platform} device(s)", flush=True)
    t_compile = time.time()
    train_iteration = dp.compile(state)
    setup["compile_s"] = time.time() - t_compile
    print(f"[{method}] compiled in {setup['compile_s']:.1f} s", flush=True)
    title = f"01_train_teacher_student: {method} ({recipe})"
    stopped_early = False
    with run.IterationLog(ckpt_dir / "metrics.jsonl", info_dir, start_it, title, env_cfg.ctrl_dt_s) as log:
        speed = run.Throughput(ppo_cfg.num_envs * ppo_cfg.unroll_length, time.time(), start_it)
        for it in range(start_it, num_iterations):
            state, metrics = train_iteration(state)
            m = run.jsonable_metrics(jax.device_get(metrics))
            now, done_it = time.time(), it + 1
            row = {"iteration": done_it, "env_steps": int(state.env_steps), **m}
            timing = {"iteration": done_it, "wall_s": now - t_start}
            # steps/s and ETA from the first iteration on (compiled above, so without compile)
            if it == start_it:
                timing.update(setup, first_iteration_s=now - t_compile - setup["compile_s"])
            log_step = done_it % log_every == 0 or done_it == num_iterations or it == start_it
            if log_step:
                timing["env_steps_per_s"] = speed.update(now, done_it)
                eta_min = speed.minutes_for(num_iterations - done_it)
                ckpt_min = speed.minutes_for(run.next_checkpoint(done_it, checkpoint_every, num_iterations)
                                             - done_it)
                print(run.progress_line(method, done_it, num_iterations, speed.steps_per_s, m, eta_min,
                                        ckpt_min), flush=True)
            log.add(row, timing)
            if log_step:  # the live dashboard (with steps/s and ETA) next to the TensorBoard logs
                log.write_dashboard(eta_s=eta_min * 60)
            diverged = ppo.divergence_message(m)
            if diverged:  # before any checkpoint of this iteration: the cached ones stay good
                raise SystemExit(run.divergence_error(method, done_it, diverged, log.log_path, ckpt_dir))
            log.tensorboard(done_it)
            over_budget = parallel.agree(max_minutes > 0 and (now - t_start) / 60 >= max_minutes)
            if done_it % checkpoint_every == 0 or done_it == num_iterations or over_budget:
                t_save = time.time()
                run.save_checkpoints(ckpt_dir, state, done_it)
                speed.pause(time.time() - t_save)  # steps/s counts training only
            if over_budget and done_it < num_iterations:
                stopped_early = True
                print(f"[{method}] --max-minutes {max_minutes} reached at iteration {done_it}; "
                      f"checkpoint in {ckpt_dir}, continue with --resume", flush=True)
                break
    state = parallel.to_host(state)
    if int(state.iteration) >= num_iterations and checkpoint.latest_checkpoint(ckpt_dir) is None:
        run.save_checkpoints(ckpt_dir, state, int(state.iteration))

    # ---- outputs of this method (reproducible: no wall times, no host; those went to run_info/)
    rows = log.write_curves(curves_dir)
    run.write_policy(out_dir / "policies" / method, state, net_cfg, ppo_cfg, seed, recipe, env_cfg_dict)
    return run.method_result(state, num_iterations, rows[-1] if rows else {}, log.timings, setup, devices,
                             time.time() - t_start, stopped_early)


__all__ = ["EnvFactory", "gaphl_env", "learn"]
