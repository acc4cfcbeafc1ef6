"""Stage 01: Successive Teacher-Student PPO and the paper's baselines (paper Sec. III-C/D, Algorithm 1).

Inputs:  none (the env is built from ``gaphl.sim.env``; ``--env-factory module:function`` swaps it, e.g. tests).
Outputs (under ``--out-dir``; the same bytes for the same inputs and seed, however many devices ran them):
  ``policies/<method>/``        self-describing policy folder (``gaphl.rl.checkpoint.load_policy``): student
                                (deployable) and, except for `baseline`, teacher
  ``curves/<method>/``          ``metrics.jsonl`` (one line per iteration), ``report.html`` (a self-contained dashboard)
  ``curves/*.png``, ``config.json``, ``metrics.json``  reward and terrain level per method; Args; summary
  ``run_info/``                 what differs between runs, outside the cached outputs: ``<method>/timings.jsonl``
                                (wall time, env steps/s, compile time), ``<method>/tb`` (TensorBoard),
                                ``<method>/report.html`` (the live dashboard with steps/s and ETA), ``summary.json``
                                (device, wall time, steps/s per method)
Training checkpoints go to ``--checkpoint-dir`` (default ``<out-dir>/checkpoints``; give a persistent
folder to continue a run across calls with ``--resume``). With ``--max-minutes`` the stage stops at a
checkpoint once the budget is spent, writes what it has (``"complete": false``) and exits with code 75
(EX_TEMPFAIL) so the runner does not cache a partial result; call again with ``--resume``.

Devices (README "Multiple GPUs"): with several local devices and several methods, the methods run at once, one
child process per device (``CUDA_VISIBLE_DEVICES``), each writing its own method's outputs; with one device they
run one after another. ``--devices-per-method N`` trains each method data parallel over N devices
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

import jax

from gaphl.core import compile_cache
from gaphl.core import stage_io as sio
from gaphl.core.fileio import write_json_atomic
from gaphl.rl import checkpoint, networks, parallel, ppo, recipes
from gaphl.rl import training_run as run

_P = ppo.PPOConfig()
_N = networks.NetworkConfig()


@dataclasses.dataclass(frozen=True)
class Args:
    out_dir: Path
    """Output folder (the runner's temp dir)."""
    recipe: str = "paper"
    """Training recipe (gaphl.rl.recipes): paper (the paper's Table rewards as printed), walk_flat (walking on a
    plane), walk_terrain (climbing; start it with --init-from the walk_flat checkpoint dir)."""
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
    num_envs: int = _P.num_envs
    """Parallel environments N (all devices of a method together)."""
    num_iterations: int = 8000
    """PPO iterations per method."""
    unroll_length: int = _P.unroll_length
    """Env steps per env per iteration."""
    num_epochs: int = _P.num_epochs
    """Epochs per iteration."""
    num_minibatches: int = _P.num_minibatches
    """Minibatches per epoch."""
    discount: float = _P.discount
    """gamma."""
    gae_lambda: float = _P.gae_lambda
    """GAE lambda."""
    clip_epsilon: float = _P.clip_epsilon
    """PPO ratio / value clip."""
    value_loss_coef: float = _P.value_loss_coef
    """Value-loss weight."""
    entropy_coef: float = _P.entropy_coef
    """Entropy bonus weight."""
    max_grad_norm: float = _P.max_grad_norm
    """Gradient global-norm clip."""
    learning_rate: float = _P.learning_rate
    """Initial PPO learning rate."""
    desired_kl: float = _P.desired_kl
    """Adaptive-KL target (<= 0: fixed learning rate)."""
    student_learning_rate: float = _P.student_learning_rate
    """Learning rate of the student encoder (L_rec)."""
    mirror_loss_weight: float = _P.mirror_loss_weight
    """Mirror-loss weight (0: off)."""
    gate_start_iteration: int = _P.gate_start_iteration
    """sts: teacher-only iterations before the switch gate opens."""
    gate_ramp_iterations: int = _P.gate_ramp_iterations
    """sts: iterations over which the student share rises to student_ratio_max."""
    student_ratio_max: float = _P.student_ratio_max
    """sts: final student share."""
    cts_student_ratio: float = _P.cts_student_ratio
    """cts: fixed student share from iteration 0."""
    penalty_scale_start: float = _P.penalty_scale_start
    """Penalty curriculum: factor on the negative reward terms at iteration 0 (1: the paper's weights throughout)."""
    penalty_ramp_iterations: int = _P.penalty_ramp_iterations
    """Iterations over which the penalty factor rises linearly to 1."""
    normalizer_warmup_iterations: int = _P.normalizer_warmup_iterations
    """First iterations that only gather observation statistics (no SGD step)."""
    pri_encoder_hidden: tuple[int, ...] = _N.pri_encoder_hidden
    """E_pri hidden layers."""
    pro_encoder_hidden: tuple[int, ...] = _N.pro_encoder_hidden
    """E_pro (history) hidden layers."""
    per_encoder_hidden: tuple[int, ...] = _N.per_encoder_hidden
    """Height-map encoder hidden layers."""
    pri_latent_dim: int = _N.pri_latent_dim
    """E_pri / E_pro output size."""
    per_latent_dim: int = _N.per_latent_dim
    """Height-map encoder output size."""
    head_hidden: tuple[int, ...] = _N.head_hidden
    """Policy head hidden layers."""
    critic_hidden: tuple[int, ...] = _N.critic_hidden
    """Critic hidden layers."""
    init_noise_std: float = _N.init_noise_std
    """Initial action std."""
    head_output_init_scale: float = _N.head_output_init_scale
    """Std multiplier of the policy head's output-layer init (0.01: initial actions ~ default pose)."""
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
    env_factory: str = ""
    """'' = GaphlEnv (make_gaphl_env below); else 'module:function' returning (batched env, mirror_obs_fn,
    mirror_action_fn), called as f(num_envs=, gait_action_enabled=, gait_clock_enabled=) (tests' fake env)."""
    devices_per_method: int = 1
    """Devices each method trains on, data parallel (gaphl.rl.parallel; must divide num_envs). Not a pipeline param:
    N > 1 draws other minibatches (the same curve within seed noise, not the same bytes), so the runner's cached
    artifacts are always N = 1; use it in direct calls (README "Multiple GPUs")."""
    concurrent_methods: bool = True
    """With at least 2 x devices-per-method local devices, train the methods at once, one child process per device
    group (the same outputs as one after another); --no-concurrent-methods: one after another."""
    worker: bool = False
    """Internal (set by a concurrent parent for its children): train only --methods' one method and write its
    policy, curves and run_info/<method>/summary.json, not config.json, metrics.json or the figures."""


# ---- one source per setting: every PPOConfig / NetworkConfig field is a flag of Args or listed as not exposed
check_flag_mapping = functools.partial(run.check_flag_mapping, args_cls=Args)
check_flag_mapping(ppo.PPOConfig, run.PPO_FLAGS, run.PPO_NOT_EXPOSED)
check_flag_mapping(networks.NetworkConfig, run.NETWORK_FLAGS, run.NETWORK_NOT_EXPOSED)
child_argv = functools.partial(run.child_argv, script=Path(__file__))


def make_gaphl_env(num_envs: int, gait_action_enabled: bool, gait_clock_enabled: bool, recipe: str = "paper"):
    """GaphlEnv with the recipe's config (gait flags for `sts_nogait`) and gaphl.sim.mirror's maps."""
    from gaphl.sim import env as env_lib
    from gaphl.sim import mirror

    del num_envs  # GaphlEnv vmaps itself over the batch of reset keys
    env_cfg = dataclasses.replace(recipes.get(recipe).env, gait_action_enabled=gait_action_enabled,
                                  gait_clock_enabled=gait_clock_enabled)
    return env_lib.GaphlEnv(env_cfg), mirror.mirror_obs, mirror.mirror_action


# ----------------------------------------------------------------------------------------------
# One method on this process's devices
# ----------------------------------------------------------------------------------------------
def train_method(args: Args, method: str, ckpt_root: Path, factory, net_cfg, t_start: float) -> dict:
    """Train ``method`` and write its policy, curves and run_info; returns {"summary", "timing", "stopped_early"}."""
    curves_dir, info_dir = args.out_dir / "curves" / method, sio.run_info_dir(args.out_dir) / method
    cfg = run.ppo_config(args, method)
    gait = method != "sts_nogait"
    devices = run.method_devices(args.devices_per_method)
    platform = devices[0].platform
    print(run.setup_line(method, cfg.num_envs, len(devices), platform, bool(args.env_factory),
                         compile_cache.cache_dir()), flush=True)
    t_setup = time.time()
    env, mirror_obs_fn, mirror_action_fn = factory(num_envs=cfg.num_envs, gait_action_enabled=gait,
                                                   gait_clock_enabled=gait, recipe=args.recipe)
    ckpt_dir = Path(ckpt_root) / method
    dp = parallel.DataParallel(env, cfg, net_cfg, mirror_obs_fn, mirror_action_fn, devices=devices)

    # ---- init, resume or warm start
    state = ppo.init_training_state(env, cfg, net_cfg, jax.random.PRNGKey(args.seed))
    start = run.choose_start(ckpt_dir, args.resume, args.init_from, args.init_from_policy, method)
    state = run.start_state(state, method, *start)
    env_cfg = run.method_env_config(args.recipe, method)
    env_cfg_dict = recipes.env_config_to_dict(env_cfg)
    write_json_atomic(ckpt_dir / "recipe.json", {"recipe": args.recipe, "env": env_cfg_dict})
    start_it = int(state.iteration)
    state = dp.place(state)

    # ALGO LOGIC: one jitted PPO iteration (rollout -> GAE -> epochs x minibatches), compiled ahead of the loop
    setup = {"env_setup_s": time.time() - t_setup}
    print(f"[{method}] env built and reset in {setup['env_setup_s']:.1f} s; compiling the training step for "
          f"{cfg.num_envs} envs on {len(devices)} {platform} device(s)", flush=True)
    t_compile = time.time()
    train_iteration = dp.compile(state)
    setup["compile_s"] = time.time() - t_compile
    print(f"[{method}] compiled in {setup['compile_s']:.1f} s", flush=True)
    title = f"01_train_teacher_student: {method} ({args.recipe})"
    stopped_early = False
    with run.IterationLog(ckpt_dir / "metrics.jsonl", info_dir, start_it, title, env_cfg.ctrl_dt_s) as log:
        speed = run.Throughput(cfg.num_envs * cfg.unroll_length, time.time(), start_it)
        for it in range(start_it, args.num_iterations):
            state, metrics = train_iteration(state)
            m = run.jsonable_metrics(jax.device_get(metrics))
            now, done_it = time.time(), it + 1
            row = {"iteration": done_it, "env_steps": int(state.env_steps), **m}
            timing = {"iteration": done_it, "wall_s": now - t_start}
            if it == start_it:  # steps/s and ETA from the first iteration on (compiled above, so without compile)
                timing.update(setup, first_iteration_s=now - t_compile - setup["compile_s"])
            log_step = done_it % args.log_every == 0 or done_it == args.num_iterations or it == start_it
            if log_step:
                timing["env_steps_per_s"] = speed.update(now, done_it)
                eta_min = speed.minutes_for(args.num_iterations - done_it)
                ckpt_min = speed.minutes_for(run.next_checkpoint(done_it, args.checkpoint_every, args.num_iterations)
                                             - done_it)
                print(run.progress_line(method, done_it, args.num_iterations, speed.steps_per_s, m, eta_min,
                                        ckpt_min), flush=True)
            log.add(row, timing)
            if log_step:  # the live dashboard (with steps/s and ETA) next to the TensorBoard logs
                log.write_dashboard(eta_s=eta_min * 60)
            diverged = ppo.divergence_message(m)
            if diverged:  # before any checkpoint of this iteration: the cached ones stay good
                raise SystemExit(run.divergence_error(method, done_it, diverged, log.log_path, ckpt_dir))
            log.tensorboard(done_it)
            over_budget = parallel.agree(args.max_minutes > 0 and (now - t_start) / 60 >= args.max_minutes)
            if done_it % args.checkpoint_every == 0 or done_it == args.num_iterations or over_budget:
                t_save = time.time()
                run.save_checkpoints(ckpt_dir, state, done_it)
                speed.pause(time.time() - t_save)  # steps/s counts training only
            if over_budget and done_it < args.num_iterations:
                stopped_early = True
                print(f"[{method}] --max-minutes {args.max_minutes} reached at iteration {done_it}; "
                      f"checkpoint in {ckpt_dir}, continue with --resume", flush=True)
                break
    state = parallel.to_host(state)
    if int(state.iteration) >= args.num_iterations and checkpoint.latest_checkpoint(ckpt_dir) is None:
        run.save_checkpoints(ckpt_dir, state, int(state.iteration))

    # ---- outputs of this method (reproducible: no wall times, no host; those went to run_info/)
    rows = log.write_curves(curves_dir)
    run.write_policy(args.out_dir / "policies" / method, state, net_cfg, cfg, args.seed, args.recipe, env_cfg_dict)
    return run.method_result(state, args.num_iterations, rows[-1] if rows else {}, log.timings, setup, devices,
                             time.time() - t_start, stopped_early)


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
    if args.concurrent_methods and not args.worker and len(args.methods) > 1 and "JAX_COORDINATOR_ADDRESS" not in os.environ:
        groups = parallel.device_groups(*parallel.probe_local_devices(), args.devices_per_method, dict(os.environ))
    if groups:  # several methods at once: one child process per device group (gaphl.rl.parallel)
        results = run.run_concurrently(args, ckpt_root, groups, script=Path(__file__))
    else:
        factory = run.load_factory(args.env_factory, make_gaphl_env)
        net_cfg = run.network_config(args)
        results = {}
        for method in args.methods:
            results[method] = train_method(args, method, ckpt_root, factory, net_cfg, t_start)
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
