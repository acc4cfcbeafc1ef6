"""Stage 01: Successive Teacher-Student PPO and the paper's baselines (paper Sec. III-C/D, Algorithm 1).

Inputs:  none (the env is built from ``gaphl.env``; ``--env-factory module:function`` swaps it, e.g. tests).
Outputs (under ``--out-dir``):
  ``policies/<method>/``        self-describing policy folder (``gaphl.checkpoint.load_policy``): student
                                (deployable) and, except for `baseline`, teacher
  ``curves/<method>/``          ``metrics.jsonl`` (one line per iteration), TensorBoard logs and ``report.html``
                                (a self-contained dashboard, refreshed at every log step)
  ``curves/*.png``              episode reward and terrain level (teacher / student envs) per method
  ``config.json``, ``metrics.json``
Training checkpoints go to ``--checkpoint-dir`` (default ``<out-dir>/checkpoints``; give a persistent
folder to continue a run across calls with ``--resume``). With ``--max-minutes`` the stage stops at a
checkpoint once the budget is spent, writes what it has (``"complete": false``) and exits with code 75
(EX_TEMPFAIL) so the runner does not cache a partial result; call again with ``--resume``.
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

from gaphl import checkpoint, compile_cache, dashboard, networks, ppo, recipes
from gaphl.cli import to_jsonable

_P = ppo.PPOConfig()
_N = networks.NetworkConfig()
EXIT_STOPPED_EARLY = 75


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
    """Parallel environments N."""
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
    normalizer_warmup_iterations: int = _P.normalizer_warmup_iterations
    """First iterations that only gather observation statistics (no SGD step)."""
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


def _fmt(metrics: dict, key: str, spec: str) -> str:
    """One progress-line value; NaN metrics arrive as None (jsonable_metrics)."""
    v = metrics.get(key)
    return "nan" if v is None else format(v, spec)


def ppo_config(args: Args, method: str) -> ppo.PPOConfig:
    names = {f.name for f in dataclasses.fields(ppo.PPOConfig)} - {"method"}
    cfg = ppo.PPOConfig(method=method, **{n: getattr(args, n) for n in names if hasattr(args, n)})
    return recipes.apply(recipes.get(args.recipe), "ppo", cfg, ppo.PPOConfig(method=method))


def network_config(args: Args) -> networks.NetworkConfig:
    cfg = networks.NetworkConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(networks.NetworkConfig)
                                    if hasattr(args, f.name)})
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
        ax.legend(fontsize=8)
        fig.tight_layout()
        tmp = curves_dir / f".{name}.png.tmp.png"
        fig.savefig(tmp, dpi=120)
        plt.close(fig)
        os.replace(tmp, curves_dir / f"{name}.png")


def main(args: Args) -> int:
    compile_cache.enable()
    out_dir = args.out_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "config.json").write_text(json.dumps(to_jsonable(dataclasses.asdict(args)), indent=2))
    ckpt_root = args.checkpoint_dir or out_dir / "checkpoints"
    curves_dir = out_dir / "curves"
    curves_dir.mkdir(exist_ok=True)
    factory = load_factory(args.env_factory)
    net_cfg = network_config(args)
    t_start = time.time()
    summary: dict = {"methods": {}, "device": str(jax.devices()[0].device_kind), "complete": True}
    runs: dict[str, list[dict]] = {}

    for method in args.methods:
        cfg = ppo_config(args, method)
        gait = method != "sts_nogait"
        env, mirror_obs_fn, mirror_action_fn = factory(num_envs=cfg.num_envs, gait_action_enabled=gait,
                                                       gait_clock_enabled=gait, recipe=args.recipe)
        ckpt_dir = Path(ckpt_root) / method
        log_path = ckpt_dir / "metrics.jsonl"
        ckpt_dir.mkdir(parents=True, exist_ok=True)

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
        rows = read_jsonl(log_path, max_iteration=start_it)
        tmp = log_path.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
        os.replace(tmp, log_path)

        # ALGO LOGIC: one jitted PPO iteration (rollout -> GAE -> epochs x minibatches)
        train_iteration = jax.jit(ppo.make_train_iteration(env, cfg, net_cfg, mirror_obs_fn, mirror_action_fn),
                                  donate_argnums=0)
        writer = SummaryWriter(str(curves_dir / method / "tb"))
        steps_per_it = cfg.num_envs * cfg.unroll_length
        stopped_early = False
        t_block, it_block, sps = time.time(), start_it, float("nan")
        with log_path.open("a") as log_file:
            for it in range(start_it, args.num_iterations):
                state, metrics = train_iteration(state)
                m = jsonable_metrics(jax.device_get(metrics))
                now = time.time()
                done_it = it + 1
                if it == start_it:  # the first call includes compilation
                    t_block, it_block = now, done_it
                    m["compile_and_first_iteration_s"] = now - t_start
                row = {"iteration": done_it, "env_steps": int(state.env_steps), "wall_s": now - t_start, **m}
                if done_it % args.log_every == 0 or done_it == args.num_iterations:
                    if done_it > it_block:
                        sps = (done_it - it_block) * steps_per_it / (now - t_block)
                        t_block, it_block = now, done_it
                    row["env_steps_per_s"] = sps
                    eta_min = (args.num_iterations - done_it) * steps_per_it / sps / 60 if sps == sps else float("nan")
                    next_ckpt = min(args.num_iterations, -(-done_it // args.checkpoint_every) * args.checkpoint_every)
                    ckpt_min = (next_ckpt - done_it) * steps_per_it / sps / 60 if sps == sps else float("nan")
                    print(f"[{method}] it {done_it}/{args.num_iterations} | {sps:,.0f} steps/s | "
                          f"ep_return {_fmt(m, 'episode_return', '.3f')} | "
                          f"level T {_fmt(m, 'terrain_level/teacher', '.2f')} "
                          f"S {_fmt(m, 'terrain_level/student', '.2f')} | lambda {_fmt(m, 'student_ratio', '.3f')} | "
                          f"kl {_fmt(m, 'kl', '.4f')} lr {_fmt(m, 'learning_rate', '.2e')} | "
                          f"track {_fmt(m, 'probe/tracking_lin_vel', '.2f')} air {_fmt(m, 'probe/air_time_s', '.2f')} s "
                          f"dist {_fmt(m, 'probe/episode_distance_m', '.2f')} m | "
                          f"ETA {eta_min:.1f} min, next checkpoint {ckpt_min:.1f} min",
                          flush=True)
                log_file.write(json.dumps(row) + "\n")
                log_file.flush()
                rows.append(row)
                if "env_steps_per_s" in row:  # a log step: refresh the dashboard next to the TensorBoard logs
                    dashboard.write_dashboard(curves_dir / method / "report.html", rows,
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
                for k, v in row.items():
                    if isinstance(v, (int, float)) and v is not None and math.isfinite(v):
                        writer.add_scalar(k, v, done_it)
                over_budget = args.max_minutes > 0 and (now - t_start) / 60 >= args.max_minutes
                if done_it % args.checkpoint_every == 0 or done_it == args.num_iterations or over_budget:
                    t_save = time.time()
                    checkpoint.save_training_state(ckpt_dir, state, done_it)
                    checkpoint.save_transfer_state(ckpt_dir, state, done_it)
                    t_block += time.time() - t_save  # steps/s counts training only
                if over_budget and done_it < args.num_iterations:
                    stopped_early = True
                    print(f"[{method}] --max-minutes {args.max_minutes} reached at iteration {done_it}; "
                          f"checkpoint in {ckpt_dir}, continue with --resume", flush=True)
                    break
        writer.close()
        if int(state.iteration) >= args.num_iterations and checkpoint.latest_checkpoint(ckpt_dir) is None:
            checkpoint.save_training_state(ckpt_dir, state, int(state.iteration))
            checkpoint.save_transfer_state(ckpt_dir, state, int(state.iteration))

        # ---- outputs of this method
        rows = read_jsonl(log_path)
        runs[method] = rows
        dashboard.write_dashboard(curves_dir / method / "report.html", rows,
                                  f"01_train_teacher_student: {method} ({args.recipe})", ctrl_dt_s=env_ctrl_dt_s)
        (curves_dir / method).mkdir(parents=True, exist_ok=True)
        (curves_dir / method / "metrics.jsonl").write_text(log_path.read_text())
        norm = state.normalizer
        checkpoint.write_policy(
            out_dir / "policies" / method, jax.device_get(state.params), jax.device_get(norm.mean),
            jax.device_get(norm.std), net_cfg, method, cfg.obs_clip,
            extra={"iteration": int(state.iteration), "env_steps": int(state.env_steps), "seed": args.seed,
                   "recipe": args.recipe, "env_config": to_jsonable(env_cfg_dict)},
        )
        last = rows[-1] if rows else {}
        sps_all = [r["env_steps_per_s"] for r in rows if r.get("env_steps_per_s")]
        summary["methods"][method] = {
            "iterations": int(state.iteration), "env_steps": int(state.env_steps),
            "complete": int(state.iteration) >= args.num_iterations,
            "env_steps_per_s": sps_all[-1] if sps_all else None,
            **{k: last.get(k) for k in ("episode_return", "episode_length", "terrain_level/teacher",
                                        "terrain_level/student", "terrain_level/all", "student_ratio")},
        }
        if stopped_early:
            summary["complete"] = False
            break

    plot_curves(curves_dir, runs)
    if args.checkpoint_dir is None and summary["complete"]:
        shutil.rmtree(ckpt_root, ignore_errors=True)  # not a declared output; only needed to resume
    summary["wall_s"] = time.time() - t_start
    tmp = out_dir / ".metrics.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2))
    os.replace(tmp, out_dir / "metrics.json")
    return 0 if summary["complete"] and set(summary["methods"]) == set(args.methods) else EXIT_STOPPED_EARLY


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Args)))
