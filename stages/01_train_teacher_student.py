"""Stage 01: Successive Teacher-Student PPO and the paper's baselines (paper Sec. III-C/D, Algorithm 1).

Inputs:  none (the env is built from ``gaphl.env``; ``--env-factory module:function`` swaps it, e.g. tests).
Outputs (under ``--out-dir``; the same bytes for the same inputs and seed, however many devices ran them):
  ``policies/<method>/``        self-describing policy folder (``gaphl.checkpoint.load_policy``): student
                                (deployable) and, except for `baseline`, teacher
  ``curves/<method>/``          ``metrics.jsonl`` (one line per iteration) and ``report.html`` (a self-contained
                                dashboard)
  ``curves/*.png``              episode reward and terrain level (teacher / student envs) per method
  ``config.json``, ``metrics.json``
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
(``gaphl.parallel``); the pipeline runner never passes it. ``JAX_COORDINATOR_ADDRESS`` set: the stage calls
``jax.distributed.initialize()`` first (multi-host; one method at a time over all hosts' devices).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import jax
import tyro
from tensorboardX import SummaryWriter

from gaphl import checkpoint, compile_cache, dashboard, networks, parallel, ppo, recipes
from gaphl.cli import params_to_argv, to_jsonable

_P = ppo.PPOConfig()
_N = networks.NetworkConfig()
EXIT_STOPPED_EARLY = 75
RUN_SPECIFIC_KEYS = ("wall_s", "env_steps_per_s", "compile_and_first_iteration_s", "env_setup_s", "compile_s",
                     "first_iteration_s")
"""Per-iteration values that differ between runs: kept in run_info/<method>/timings.jsonl, never in curves/."""
SETUP_ESTIMATES = {  # measured time from the stage's start to the first iteration's end with GaphlEnv: env build,
    # its first reset, the training-step compile (hardly dependent on num_envs) and one iteration, cold cache
    "gpu": "~3 min (179 s measured on an H200 at 4096 envs, results/train/gpu_sts.md)",
    "cpu": "~3 min on a 2-core CPU (166 s measured for the smoke profile's 8 envs, issue #19)",
}


@dataclasses.dataclass(frozen=True)
class Args:
    out_dir: Path
    """Output folder (the runner's temp dir)."""
    recipe: str = "paper"
    """Training recipe (gaphl.recipes): paper (the paper's Table rewards as printed), walk_flat (walking on a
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
    """Devices each method trains on, data parallel (gaphl.parallel; must divide num_envs). Not a pipeline param:
    N > 1 draws other minibatches (the same curve within seed noise, not the same bytes), so the runner's cached
    artifacts are always N = 1; use it in direct calls (README "Multiple GPUs")."""
    concurrent_methods: bool = True
    """With at least 2 x devices-per-method local devices, train the methods at once, one child process per device
    group (the same outputs as one after another); --no-concurrent-methods: one after another."""
    worker: bool = False
    """Internal (set by a concurrent parent for its children): train only --methods' one method and write its
    policy, curves and run_info/<method>/summary.json, not config.json, metrics.json or the figures."""


# ---- one source per setting: every PPOConfig / NetworkConfig field is a flag of the same name or listed here
PPO_FLAGS = ("num_envs", "unroll_length", "num_epochs", "num_minibatches", "discount", "gae_lambda", "clip_epsilon",
             "value_loss_coef", "entropy_coef", "max_grad_norm", "learning_rate", "desired_kl", "student_learning_rate",
             "mirror_loss_weight", "gate_start_iteration", "gate_ramp_iterations", "student_ratio_max",
             "cts_student_ratio", "penalty_scale_start", "penalty_ramp_iterations", "normalizer_warmup_iterations")
PPO_NOT_EXPOSED = {
    "method": "one run per --methods entry",
    **{name: "set by the recipe (gaphl.recipes) or the PPOConfig default" for name in (
        "lr_factor", "min_learning_rate", "max_learning_rate", "normalize_advantages", "obs_clip", "obs_std_eps",
        "curriculum", "curriculum_step", "curriculum_min_tracking", "curriculum_min_survival", "gate_mode",
        "gate_min_terrain_level")},
}
NETWORK_FLAGS = ("pri_encoder_hidden", "pro_encoder_hidden", "per_encoder_hidden", "pri_latent_dim", "per_latent_dim",
                 "head_hidden", "critic_hidden", "init_noise_std", "head_output_init_scale")
NETWORK_NOT_EXPOSED = {"action_dim": "the env's action size (31 joint targets + gait frequency)",
                       "init_noise_std_upper_body": "set by the recipe (gaphl.recipes) or the NetworkConfig default"}


def check_flag_mapping(config_cls, flags, not_exposed, args_cls=Args) -> None:
    """Raise ValueError unless every field of ``config_cls`` is exactly one of: a flag of the same name in
    ``args_cls`` (listed in ``flags``) or an entry of ``not_exposed``."""
    fields = {f.name for f in dataclasses.fields(config_cls)}
    arg_fields = {f.name for f in dataclasses.fields(args_cls)}
    problems = []
    if unmapped := fields - set(flags) - set(not_exposed):
        problems.append(f"{config_cls.__name__} fields with no flag and not listed as not exposed: {sorted(unmapped)}")
    if unknown := (set(flags) | set(not_exposed)) - fields:
        problems.append(f"names that are no {config_cls.__name__} field: {sorted(unknown)}")
    if both := set(flags) & set(not_exposed):
        problems.append(f"both a flag and not exposed: {sorted(both)}")
    if missing := set(flags) - arg_fields:
        problems.append(f"flags missing from {args_cls.__name__}: {sorted(missing)}")
    if problems:
        raise ValueError("01_train_teacher_student: " + "; ".join(problems)
                         + " (edit PPO_FLAGS / NETWORK_FLAGS / *_NOT_EXPOSED and Args together)")


check_flag_mapping(ppo.PPOConfig, PPO_FLAGS, PPO_NOT_EXPOSED)
check_flag_mapping(networks.NetworkConfig, NETWORK_FLAGS, NETWORK_NOT_EXPOSED)


def ppo_config(args: Args, method: str) -> ppo.PPOConfig:
    cfg = ppo.PPOConfig(method=method, **{n: getattr(args, n) for n in PPO_FLAGS})
    return recipes.apply(recipes.get(args.recipe), "ppo", cfg, ppo.PPOConfig(method=method))


def network_config(args: Args) -> networks.NetworkConfig:
    cfg = networks.NetworkConfig(**{n: getattr(args, n) for n in NETWORK_FLAGS})
    return recipes.apply(recipes.get(args.recipe), "network", cfg, networks.NetworkConfig())


def method_env_config(recipe: str, method: str):
    """The recipe's EnvConfig with the gait flags of ``method`` (`sts_nogait`: no gait action, no clock)."""
    gait = method != "sts_nogait"
    return dataclasses.replace(recipes.get(recipe).env, gait_action_enabled=gait, gait_clock_enabled=gait)


def make_gaphl_env(num_envs: int, gait_action_enabled: bool, gait_clock_enabled: bool, recipe: str = "paper"):
    """GaphlEnv with the recipe's config (gait flags for `sts_nogait`) and gaphl.mirror's maps."""
    from gaphl import env as gaphl_env
    from gaphl import mirror

    del num_envs  # GaphlEnv vmaps itself over the batch of reset keys
    cfg = dataclasses.replace(recipes.get(recipe).env, gait_action_enabled=gait_action_enabled,
                              gait_clock_enabled=gait_clock_enabled)
    return gaphl_env.GaphlEnv(cfg), mirror.mirror_obs, mirror.mirror_action


def init_from_checkpoint(source_dir: Path, state, method: str):
    """``state`` (fresh, this recipe's env) with everything but the env batch from the newest transfer
    checkpoint in ``source_dir`` (any recipe: the networks and normalizer do not depend on the terrain)."""
    latest = checkpoint.latest_transfer_checkpoint(source_dir)
    if latest is None:
        raise SystemExit(f"01_train_teacher_student: --init-from: no transfer checkpoint in {source_dir}/transfer; "
                         f"train that run first (bash scripts/gpu_session.sh walk-flat MINUTES)")
    state = checkpoint.restore_transfer_state(latest, state)
    meta = source_dir / "recipe.json"
    recipe = json.loads(meta.read_text())["recipe"] if meta.is_file() else "?"
    print(f"[{method}] initialized from {latest} (recipe {recipe}, iteration {int(state.iteration)}; fresh episodes)",
          flush=True)
    return state


def load_factory(spec: str):
    if not spec:
        return make_gaphl_env
    module, _, fn = spec.partition(":")
    if not fn:
        raise ValueError(f"--env-factory {spec!r} must be 'module:function'")
    return getattr(importlib.import_module(module), fn)


def jsonable_metrics(m: dict) -> dict:
    return {k: (None if not math.isfinite(v) else v) for k, v in ((k, float(v)) for k, v in m.items())}


def read_jsonl(path: Path, max_iteration: int | None = None) -> list[dict]:
    if not path.is_file():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if max_iteration is None or r["iteration"] <= max_iteration]


def reproducible(row: dict) -> dict:
    """``row`` without its run-specific values (RUN_SPECIFIC_KEYS; older checkpoint logs still carry them)."""
    return {k: v for k, v in row.items() if k not in RUN_SPECIFIC_KEYS}


def write_json(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    os.replace(tmp, path)


def _fmt(metrics: dict, key: str, spec: str) -> str:
    """One progress-line value; NaN metrics arrive as None (jsonable_metrics): '-' (e.g. no episode ended yet)."""
    v = metrics.get(key)
    return "-" if v is None else format(v, spec)


def plot_curves(curves_dir: Path, runs: dict[str, list[dict]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for name, keys in (("reward", ("episode_return",)), ("terrain_level", ("terrain_level/teacher", "terrain_level/student"))):
        fig, ax = plt.subplots(figsize=(7, 4))
        for method, rows in runs.items():
            for key in keys:
                pts = [(r["iteration"], r[key]) for r in rows if r.get(key) is not None]
                if pts:
                    x, y = zip(*pts, strict=True)
                    ax.plot(x, y, label=f"{method} {key.split('/')[-1]}" if len(keys) > 1 else method)
        ax.set_xlabel("iteration")
        ax.set_ylabel({"reward": "mean episode return", "terrain_level": "mean terrain level"}[name])
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
        else:  # say so instead of empty axes with an empty legend
            ax.text(0.5, 0.5, {"reward": "no episode ended in this run",
                               "terrain_level": "no terrain level reported"}[name],
                    ha="center", va="center", transform=ax.transAxes, color="0.4")
        fig.tight_layout()
        tmp = curves_dir / f".{name}.png.tmp.png"
        fig.savefig(tmp, dpi=120)
        plt.close(fig)
        os.replace(tmp, curves_dir / f"{name}.png")


# ----------------------------------------------------------------------------------------------
# One method on this process's devices
# ----------------------------------------------------------------------------------------------
def train_method(args: Args, method: str, ckpt_root: Path, factory, net_cfg, t_start: float) -> dict:
    """Train ``method`` and write its policy, curves and run_info; returns {"summary", "timing", "stopped_early"}."""
    out_dir = args.out_dir
    curves_dir, info_dir = out_dir / "curves" / method, out_dir / "run_info" / method
    info_dir.mkdir(parents=True, exist_ok=True)
    cfg = ppo_config(args, method)
    gait = method != "sts_nogait"
    devices = jax.devices() if jax.process_count() > 1 else jax.local_devices()[:args.devices_per_method]
    if len(devices) < args.devices_per_method:
        raise SystemExit(f"01_train_teacher_student: --devices-per-method {args.devices_per_method} but this process "
                         f"sees {len(devices)} device(s) ({devices}); lower it or free the devices")
    platform = devices[0].platform
    estimate = ("a custom env (--env-factory): no measured estimate" if args.env_factory
                else SETUP_ESTIMATES.get(platform, "no measured estimate for this platform"))
    print(f"[{method}] building the env for {cfg.num_envs} envs on {len(devices)} {platform} device(s), its first "
          f"reset and the training step's compile: {estimate} in all, much less once the persistent compilation "
          f"cache ({compile_cache.cache_dir() or 'off'}) holds the programs", flush=True)
    t_setup = time.time()
    env, mirror_obs_fn, mirror_action_fn = factory(num_envs=cfg.num_envs, gait_action_enabled=gait,
                                                   gait_clock_enabled=gait, recipe=args.recipe)
    ckpt_dir = Path(ckpt_root) / method
    log_path = ckpt_dir / "metrics.jsonl"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    dp = parallel.DataParallel(env, cfg, net_cfg, mirror_obs_fn, mirror_action_fn, devices=devices)

    # ---- init or resume
    state = ppo.init_training_state(env, cfg, net_cfg, jax.random.PRNGKey(args.seed))
    latest = checkpoint.latest_checkpoint(ckpt_dir) if args.resume else None
    transfer = checkpoint.latest_transfer_checkpoint(ckpt_dir) if args.resume else None
    if latest is not None and (transfer is None or transfer.name <= latest.name):
        state = checkpoint.restore_training_state(latest, state)
        print(f"[{method}] resumed from {latest} (iteration {int(state.iteration)})", flush=True)
    elif transfer is not None:  # e.g. carried from another machine without the env batch
        state = init_from_checkpoint(ckpt_dir, state, method)
    elif args.init_from is not None:
        state = init_from_checkpoint(Path(args.init_from) / method, state, method)
    elif args.init_from_policy is not None:
        state = checkpoint.warm_start_from_policy(Path(args.init_from_policy) / method, state)
        print(f"[{method}] warm start from {Path(args.init_from_policy) / method} (iteration "
              f"{int(state.iteration)}; fresh optimizers and curricula)", flush=True)
    env_cfg = method_env_config(args.recipe, method)
    env_cfg_dict = recipes.env_config_to_dict(env_cfg)
    env_ctrl_dt_s = env_cfg.ctrl_dt_s
    (ckpt_dir / "recipe.json").write_text(json.dumps(to_jsonable({"recipe": args.recipe, "env": env_cfg_dict}),
                                                     indent=2))
    start_it = int(state.iteration)
    rows = [reproducible(r) for r in read_jsonl(log_path, max_iteration=start_it)]
    tmp = log_path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    os.replace(tmp, log_path)
    state = dp.place(state)

    # ALGO LOGIC: one jitted PPO iteration (rollout -> GAE -> epochs x minibatches), compiled ahead of the loop
    env_setup_s = time.time() - t_setup
    print(f"[{method}] env built and reset in {env_setup_s:.1f} s; compiling the training step for {cfg.num_envs} envs "
          f"on {len(devices)} {platform} device(s)", flush=True)
    t_compile = time.time()
    train_iteration = dp.compile(state)
    compile_s = time.time() - t_compile
    print(f"[{method}] compiled in {compile_s:.1f} s", flush=True)
    writer = SummaryWriter(str(info_dir / "tb"))
    steps_per_it = cfg.num_envs * cfg.unroll_length
    stopped_early = False
    timings: list[dict] = []
    t_block, it_block, sps = time.time(), start_it, float("nan")
    with log_path.open("a") as log_file, (info_dir / "timings.jsonl").open("w") as timing_file:
        for it in range(start_it, args.num_iterations):
            state, metrics = train_iteration(state)
            m = jsonable_metrics(jax.device_get(metrics))
            now = time.time()
            done_it = it + 1
            row = {"iteration": done_it, "env_steps": int(state.env_steps), **m}
            timing = {"iteration": done_it, "wall_s": now - t_start}
            if it == start_it:  # steps/s and ETA from the first iteration on (compiled above, so without compile)
                sps = steps_per_it / (now - t_block)
                t_block, it_block = now, done_it
                timing.update(env_setup_s=env_setup_s, compile_s=compile_s, first_iteration_s=now - t_compile - compile_s)
            log_step = done_it % args.log_every == 0 or done_it == args.num_iterations or it == start_it
            if log_step:
                if done_it > it_block:
                    sps = (done_it - it_block) * steps_per_it / (now - t_block)
                    t_block, it_block = now, done_it
                timing["env_steps_per_s"] = sps
                eta_min = (args.num_iterations - done_it) * steps_per_it / sps / 60
                next_ckpt = min(args.num_iterations, -(-done_it // args.checkpoint_every) * args.checkpoint_every)
                ckpt_min = (next_ckpt - done_it) * steps_per_it / sps / 60
                print(f"[{method}] it {done_it}/{args.num_iterations} | {sps:,.0f} steps/s | "
                      f"ep_return {_fmt(m, 'episode_return', '.3f')} | "
                      f"level T {_fmt(m, 'terrain_level/teacher', '.2f')} "
                      f"S {_fmt(m, 'terrain_level/student', '.2f')} | lambda {_fmt(m, 'student_ratio', '.3f')} | "
                      f"kl {_fmt(m, 'kl', '.4f')} lr {_fmt(m, 'learning_rate', '.2e')} | "
                      f"track {_fmt(m, 'probe/tracking_lin_vel', '.2f')} air {_fmt(m, 'probe/air_time_s', '.2f')} s "
                      f"dist {_fmt(m, 'probe/episode_distance_m', '.2f')} m | "
                      f"ETA {eta_min:.1f} min, next checkpoint {ckpt_min:.1f} min", flush=True)
            log_file.write(json.dumps(row) + "\n")
            log_file.flush()
            timing_file.write(json.dumps(timing) + "\n")
            timing_file.flush()
            rows.append(row)
            timings.append(timing)
            if log_step:  # the live dashboard (with steps/s and ETA) next to the TensorBoard logs
                dashboard.write_dashboard(info_dir / "report.html", _with_timings(rows, timings),
                                          f"01_train_teacher_student: {method} ({args.recipe})",
                                          eta_s=eta_min * 60, ctrl_dt_s=env_ctrl_dt_s)
            diverged = ppo.divergence_message(m)
            if diverged:  # before any checkpoint of this iteration: the cached ones stay good
                good = checkpoint.latest_checkpoint(ckpt_dir)
                raise SystemExit(
                    f"01_train_teacher_student: [{method}] training diverged at iteration {done_it}: {diverged}. "
                    f"Nothing of this iteration was saved; the newest good checkpoint is "
                    f"{good if good is not None else '(none yet)'}. Fix: look at the last rows of {log_path} "
                    f"(reward terms, kl, learning_rate), lower --learning-rate or --desired-kl (or the reward "
                    f"term that blew up), then rerun with --resume --checkpoint-dir {ckpt_dir}.")
            for k, v in {**row, **timing}.items():
                if isinstance(v, (int, float)) and v is not None and math.isfinite(v):
                    writer.add_scalar(k, v, done_it)
            over_budget = parallel.agree(args.max_minutes > 0 and (now - t_start) / 60 >= args.max_minutes)
            if done_it % args.checkpoint_every == 0 or done_it == args.num_iterations or over_budget:
                t_save = time.time()
                host_state = parallel.to_host(state)  # the env batch from every device (and host)
                checkpoint.save_training_state(ckpt_dir, host_state, done_it)
                checkpoint.save_transfer_state(ckpt_dir, host_state, done_it)
                t_block += time.time() - t_save  # steps/s counts training only
            if over_budget and done_it < args.num_iterations:
                stopped_early = True
                print(f"[{method}] --max-minutes {args.max_minutes} reached at iteration {done_it}; "
                      f"checkpoint in {ckpt_dir}, continue with --resume", flush=True)
                break
    writer.close()
    state = parallel.to_host(state)
    if int(state.iteration) >= args.num_iterations and checkpoint.latest_checkpoint(ckpt_dir) is None:
        checkpoint.save_training_state(ckpt_dir, state, int(state.iteration))
        checkpoint.save_transfer_state(ckpt_dir, state, int(state.iteration))

    # ---- outputs of this method (reproducible: no wall times, no host; those went to run_info/)
    rows = [reproducible(r) for r in read_jsonl(log_path)]
    title = f"01_train_teacher_student: {method} ({args.recipe})"
    dashboard.write_dashboard(curves_dir / "report.html", rows, title, ctrl_dt_s=env_ctrl_dt_s)
    dashboard.write_dashboard(info_dir / "report.html", _with_timings(rows, timings), title, ctrl_dt_s=env_ctrl_dt_s)
    (curves_dir / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    norm = state.normalizer
    checkpoint.write_policy(
        out_dir / "policies" / method, jax.device_get(state.params), jax.device_get(norm.mean),
        jax.device_get(norm.std), net_cfg, method, cfg.obs_clip,
        extra={"iteration": int(state.iteration), "env_steps": int(state.env_steps), "seed": args.seed,
               "recipe": args.recipe, "env_config": to_jsonable(env_cfg_dict)},
    )
    last = rows[-1] if rows else {}
    sps_all = [t["env_steps_per_s"] for t in timings if t.get("env_steps_per_s")]
    return {
        "summary": {"iterations": int(state.iteration), "env_steps": int(state.env_steps),
                    "complete": int(state.iteration) >= args.num_iterations,
                    **{k: last.get(k) for k in ("episode_return", "episode_length", "terrain_level/teacher",
                                                "terrain_level/student", "terrain_level/all", "student_ratio")}},
        "timing": {"env_steps_per_s": sps_all[-1] if sps_all else None, "env_setup_s": env_setup_s,
                   "compile_s": compile_s,
                   "devices": [str(d) for d in devices], "device_kind": devices[0].device_kind,
                   "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"),
                   "wall_s": time.time() - t_start},
        "stopped_early": stopped_early,
    }


def _with_timings(rows: list[dict], timings: list[dict]) -> list[dict]:
    by_it = {t["iteration"]: t for t in timings}
    return [{**r, **by_it.get(r["iteration"], {})} for r in rows]


# ----------------------------------------------------------------------------------------------
# Several methods at once: one child process per device group (gaphl.parallel)
# ----------------------------------------------------------------------------------------------
def child_argv(args: Args, method: str, ckpt_root: Path) -> list[str]:
    """This script's command line for one method's child (only the values that differ from Args' defaults)."""
    changed = {f.name: getattr(args, f.name) for f in dataclasses.fields(Args)
               if f.name != "out_dir" and getattr(args, f.name) != f.default}
    changed.update(methods=[method], checkpoint_dir=str(ckpt_root), worker=True)
    return [sys.executable, str(Path(__file__).resolve()), "--out-dir", str(args.out_dir),
            *params_to_argv(to_jsonable(changed))]


def run_concurrently(args: Args, ckpt_root: Path, groups: list[dict[str, str]]) -> dict[str, dict]:
    """Each method in its own child process on a free device group (a queue when methods outnumber groups)."""
    print(f"01_train_teacher_student: {len(args.methods)} methods on {len(groups)} device groups of "
          f"{args.devices_per_method}: one process each ({', '.join(args.methods)})", flush=True)
    codes = parallel.run_on_device_groups({m: child_argv(args, m, ckpt_root) for m in args.methods}, groups)
    failed = {m: c for m, c in codes.items() if c not in (0, EXIT_STOPPED_EARLY)}
    if failed:
        raise SystemExit(f"01_train_teacher_student: method process(es) failed: {failed} (their output is above; "
                         f"rerun one alone with --methods METHOD to see it by itself)")
    return {m: json.loads((args.out_dir / "run_info" / m / "summary.json").read_text()) for m in args.methods}


def main(args: Args) -> int:
    parallel.maybe_initialize_distributed()
    compile_cache.enable()
    out_dir = args.out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt_root = Path(args.checkpoint_dir or out_dir / "checkpoints")
    if not args.worker:
        (out_dir / "config.json").write_text(json.dumps(to_jsonable(dataclasses.asdict(args)), indent=2))
    t_start = time.time()
    groups = []
    if args.concurrent_methods and not args.worker and len(args.methods) > 1 and "JAX_COORDINATOR_ADDRESS" not in os.environ:
        groups = parallel.device_groups(*parallel.probe_local_devices(), args.devices_per_method, dict(os.environ))
    if groups:
        results = run_concurrently(args, ckpt_root, groups)
    else:
        factory = load_factory(args.env_factory)
        net_cfg = network_config(args)
        results = {}
        for method in args.methods:
            results[method] = train_method(args, method, ckpt_root, factory, net_cfg, t_start)
            if args.worker:
                write_json(out_dir / "run_info" / method / "summary.json", results[method])
            if results[method]["stopped_early"]:
                break
    complete = all(not r["stopped_early"] for r in results.values()) and set(results) == set(args.methods)
    if args.worker:
        return 0 if complete else EXIT_STOPPED_EARLY

    curves_dir = out_dir / "curves"
    curves_dir.mkdir(exist_ok=True)
    plot_curves(curves_dir, {m: read_jsonl(curves_dir / m / "metrics.jsonl") for m in results})
    if args.checkpoint_dir is None and complete:
        shutil.rmtree(ckpt_root, ignore_errors=True)  # not a declared output; only needed to resume
    write_json(out_dir / "metrics.json", {"methods": {m: r["summary"] for m, r in results.items()}, "complete": complete})
    (out_dir / "run_info").mkdir(exist_ok=True)
    write_json(out_dir / "run_info" / "summary.json",
               {"wall_s": time.time() - t_start, "concurrent_device_groups": len(groups),
                "devices_per_method": args.devices_per_method, "methods": {m: r["timing"] for m, r in results.items()}})
    return 0 if complete else EXIT_STOPPED_EARLY


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Args)))
