"""Stage 01's bookkeeping around the PPO loop: flags -> configs, where a method starts, what each iteration
logs, what a finished method writes, and the methods' child processes. The algorithm itself is
``gaphl.rl.ppo``.

| name | does |
| --- | --- |
| ``ppo_config``, ``network_config`` | ``--ppo.*`` / ``--network.*`` for one method, then the recipe's fixed fields |
| ``choose_start``, ``start_state`` | resume > transfer checkpoint > ``--init-from`` > ``--init-from-policy`` > fresh |
| ``Throughput``, ``progress_line`` | env steps/s since the last log line (checkpoint saves excluded), ETA, the progress line |
| ``IterationLog`` | ``<ckpt>/<method>/metrics.jsonl``, ``run_info/<method>/timings.jsonl``, TensorBoard, the live dashboard |
| ``policy_metadata``, ``method_result`` | ``policy.json``'s extra keys; a method's summary (metrics.json) and timing (run_info) |
| ``plot_curves`` | ``curves/reward.png`` and ``curves/terrain_level.png`` |
| ``child_argv``, ``run_concurrently`` | one child process per method on its own device group (``gaphl.rl.parallel``) |
"""  # noqa: E501 (markdown table rows cannot wrap)

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gaphl.core.cli import params_to_argv
from gaphl.core.fileio import save_figure_atomic, to_jsonable, write_text_atomic
from gaphl.core.stage_io import RUN_INFO_DIR, say_if_empty
from gaphl.rl import checkpoint, dashboard, parallel

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

    from gaphl.rl.networks import NetworkConfig
    from gaphl.rl.ppo import PPOConfig, TrainingState
    from gaphl.sim.env import EnvConfig

EXIT_STOPPED_EARLY = 75
"""Exit code (EX_TEMPFAIL) of a run that stopped at --max-minutes: the runner does not cache it."""
RUN_SPECIFIC_KEYS = ("wall_s", "env_steps_per_s", "compile_and_first_iteration_s", "env_setup_s", "compile_s",
                     "first_iteration_s")
"""Per-iteration values that differ between runs: kept in
run_info/<method>/timings.jsonl, never in curves/."""
SETUP_ESTIMATES = {
    # measured time from the stage's start to the first iteration's end with GaphlEnv: env build, its first
    # reset, the training-step compile (hardly dependent on num_envs) and one iteration, cold cache
    "gpu": "~3 min (179 s measured on an H200 at 4096 envs, results/train/gpu_sts.md)",
    "cpu": "~3 min on a 2-core CPU (166 s measured for the smoke profile's 8 envs)",
}

def ppo_config(cfg: PPOConfig, recipe: str, method: str) -> PPOConfig:
    """``method``'s PPOConfig: ``cfg`` (stage 01's ``--ppo.*``) for ``method``, then the recipe's settings (a
    contradicting flag is an error naming both, ``gaphl.rl.recipes.apply``). ``cfg.method`` must stay the
    default:
    the methods are ``--methods``."""
    from gaphl.rl import ppo, recipes

    if cfg.method != ppo.PPOConfig().method:
        raise ValueError(f"--ppo.method {cfg.method!r}: the methods are set by --methods (one run each); "
                         "drop the flag")
    cfg = dataclasses.replace(cfg, method=method)
    return recipes.apply(recipes.get(recipe), "ppo", cfg, ppo.PPOConfig(method=method))


def network_config(cfg: NetworkConfig, recipe: str) -> NetworkConfig:
    """The NetworkConfig: ``cfg`` (stage 01's ``--network.*``), then the recipe's settings."""
    from gaphl.rl import networks, recipes

    return recipes.apply(recipes.get(recipe), "network", cfg, networks.NetworkConfig())


def method_env_config(recipe: str, method: str) -> EnvConfig:
    """The recipe's EnvConfig with the gait flags of ``method`` (`sts_nogait`: no gait action, no clock)."""
    from gaphl.rl import recipes

    gait = method != "sts_nogait"
    return dataclasses.replace(recipes.get(recipe).env, gait_action_enabled=gait, gait_clock_enabled=gait)


def backend_kwargs(backend: str, native_threads: int) -> dict:
    """The env factory's physics arguments: ``backend`` always, the thread count only for "native" (a test's
    fake env takes ``backend`` alone)."""
    return {"backend": backend, **({"native_threads": native_threads} if backend == "native" else {})}


def load_factory(spec: str, default: Callable) -> Callable:
    """``default`` for '', else the function named by 'module:function'."""
    if not spec:
        return default
    module, _, fn = spec.partition(":")
    if not fn:
        raise ValueError(f"--env-factory {spec!r} must be 'module:function'")
    return getattr(importlib.import_module(module), fn)


def setup_line(method: str, num_envs: int, num_devices: int, platform: str, custom_env: bool,
               cache_dir: str | None
               ) -> str:
    """The line printed before the silent env build + compile, with the measured time it takes."""
    estimate = ("a custom env (--env-factory): no measured estimate" if custom_env
                else SETUP_ESTIMATES.get(platform, "no measured estimate for this platform"))
    return (f"[{method}] building the env for {num_envs} envs on {num_devices} {platform} "
            f"device(s), its first reset and the training step's compile: {estimate} in all, much less once "
            f"the persistent compilation cache ({cache_dir or 'off'}) holds the programs")


def method_devices(devices_per_method: int) -> list:
    """The devices one method trains on: every device of every host (multi-host), else the first
    ``devices_per_method`` local ones; SystemExit if this process sees fewer."""
    import jax

    devices = jax.devices() if jax.process_count() > 1 else jax.local_devices()[:devices_per_method]
    if len(devices) < devices_per_method:
        raise SystemExit(f"01_train_teacher_student: --devices-per-method {devices_per_method} but "
                         f"this process sees {len(devices)} device(s) ({devices}); lower it or "
                         "free the devices")
    return devices


# ---- where a method starts
def choose_start(ckpt_dir: Path, resume: bool, init_from: Path | None, init_from_policy: Path | None,
                 method: str) -> tuple[str, Path | None]:
    """("resume", checkpoint) | ("transfer", dir with transfer/) | ("policy", policy folder) | ("fresh",
    None).

    With ``resume``: the newest full checkpoint in ``ckpt_dir``, unless its transfer checkpoint is newer
    (carried from another machine without the env batch). Otherwise ``<init_from>/<method>``'s transfer
    checkpoint, then the policy folder ``<init_from_policy>/<method>``.
    """
    latest = checkpoint.latest_checkpoint(ckpt_dir) if resume else None
    transfer = checkpoint.latest_transfer_checkpoint(ckpt_dir) if resume else None
    if latest is not None and (transfer is None or transfer.name <= latest.name):
        return "resume", latest
    if transfer is not None:
        return "transfer", Path(ckpt_dir)
    if init_from is not None:
        return "transfer", Path(init_from) / method
    if init_from_policy is not None:
        return "policy", Path(init_from_policy) / method
    return "fresh", None


def start_state(state: TrainingState, method: str, kind: str, source: Path | None,
                env: Any = None) -> TrainingState:
    """``state`` (fresh, this recipe's env) restored from ``choose_start``'s choice, saying so on stdout. From
    a transfer checkpoint with ``env`` given, the env batch goes on at the checkpoint's terrain levels
    (:func:`continue_curriculum`)."""
    if kind == "resume":
        state = checkpoint.restore_training_state(source, state)
        print(f"[{method}] resumed from {source} (iteration {int(state.iteration)})", flush=True)
    # everything but the env batch (the networks and normalizer do not depend on terrain)
    elif kind == "transfer":
        latest = checkpoint.latest_transfer_checkpoint(source)
        if latest is None:
            raise SystemExit("01_train_teacher_student: --init-from: no transfer checkpoint in "
                             f"{source}/transfer; train that run first (python -m gaphl.rl.arms run "
                             "--arms walk_flat_v2 ..., or restore a committed run with arms restore)")
        state = checkpoint.restore_transfer_state(latest, state)
        meta = source / "recipe.json"
        recipe = json.loads(meta.read_text())["recipe"] if meta.is_file() else "?"
        print(f"[{method}] initialized from {latest} (recipe {recipe}, iteration {int(state.iteration)}; "
              f"fresh episodes)", flush=True)
        saved = checkpoint.transfer_curriculum(latest)
        if env is not None and saved is not None:
            state = continue_curriculum(state, env, saved, method)
    elif kind == "policy":
        state = checkpoint.warm_start_from_policy(source, state)
        print(f"[{method}] warm start from {source} (iteration {int(state.iteration)}; fresh optimizers and "
              f"curricula)", flush=True)
    return state


def continue_curriculum(state: TrainingState, env: Any, saved: dict, method: str) -> TrainingState:
    """``state`` with its env batch reset on new tiles at the saved terrain types and levels
    (``checkpoint.transfer_curriculum``; env i takes saved pair i mod N_saved, so another num_envs keeps the
    distribution), saying so; unchanged, saying why, when this env has no terrain curriculum or lacks one
    of the saved types (another recipe's terrain mix)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from gaphl.sim import terrain as T

    cfg, types, levels = getattr(env, "cfg", None), saved["terrain_type"], saved["terrain_level"]
    allowed = set(np.asarray(getattr(env, "terrain_type_ids", [])).tolist())
    if not getattr(cfg, "curriculum_enabled", False) or not set(types.tolist()) <= allowed:
        print(f"[{method}] the checkpoint's terrain levels do not fit this env (no terrain curriculum, or "
              f"other terrain types); fresh levels", flush=True)
        return state
    n = int(state.episode_length.shape[0])
    idx = np.arange(n) % types.size
    keys = jax.random.split(jax.random.fold_in(state.key, 0x7E55), n)
    zeros = jnp.zeros((T.MAX_BOXES, 3))
    env_state = jax.jit(env.reset_from)(keys, jnp.asarray(types[idx]), jnp.asarray(levels[idx]), zeros, zeros,
                                        jnp.zeros(3), 0.0, False)
    print(f"[{method}] terrain levels carried over from the checkpoint: mean {levels[idx].mean():.2f} over "
          f"{n} envs ({types.size} saved)", flush=True)
    return state.replace(env_state=env_state)


# ---- what each iteration logs
def jsonable_metrics(m: dict) -> dict:
    """Metric values as floats, NaN / inf as None."""
    return {k: (None if not math.isfinite(v) else v) for k, v in ((k, float(v)) for k, v in m.items())}


def read_jsonl(path: Path, max_iteration: int | None = None) -> list[dict]:
    """The rows of a JSONL file ([] if missing), those up to ``max_iteration`` if given."""
    if not path.is_file():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if max_iteration is None or r["iteration"] <= max_iteration]


def reproducible(row: dict) -> dict:
    """``row`` without its run-specific values (RUN_SPECIFIC_KEYS; older checkpoint logs still carry them)."""
    return {k: v for k, v in row.items() if k not in RUN_SPECIFIC_KEYS}


def write_jsonl(path: Path, rows: Sequence[dict]) -> Path:
    return write_text_atomic(path, "".join(json.dumps(r) + "\n" for r in rows))


def with_timings(rows: Sequence[dict], timings: Sequence[dict]) -> list[dict]:
    """Each row merged with the timing row of the same iteration (the live dashboard's input)."""
    by_it = {t["iteration"]: t for t in timings}
    return [{**r, **by_it.get(r["iteration"], {})} for r in rows]


@dataclasses.dataclass
class Throughput:
    """Env steps/s over the iterations since the last ``update``; ``pause`` takes time
    out (checkpoint saves)."""

    steps_per_iteration: int
    t_block: float
    """Time of the last update (or of the start)."""
    it_block: int
    """Iterations done at the last update (or at the start)."""
    steps_per_s: float = math.nan

    def update(self, now: float, done_it: int) -> float:
        if done_it > self.it_block:
            self.steps_per_s = (done_it - self.it_block) * self.steps_per_iteration / (now - self.t_block)
            self.t_block, self.it_block = now, done_it
        return self.steps_per_s

    def pause(self, seconds: float) -> None:
        self.t_block += seconds

    def minutes_for(self, iterations: int) -> float:
        """Minutes the next ``iterations`` take at the current rate."""
        return iterations * self.steps_per_iteration / self.steps_per_s / 60


def next_checkpoint(done_it: int, checkpoint_every: int, num_iterations: int) -> int:
    """The iteration of the next checkpoint (``done_it`` itself when it is one)."""
    return min(num_iterations, -(-done_it // checkpoint_every) * checkpoint_every)


def _fmt(metrics: dict, key: str, spec: str) -> str:
    """One progress-line value; NaN metrics arrive as None (jsonable_metrics): '-' (e.g.
    no episode ended yet)."""
    v = metrics.get(key)
    return "-" if v is None else format(v, spec)


def progress_line(method: str, done_it: int, num_iterations: int, steps_per_s: float, m: dict, eta_min: float,
                  checkpoint_min: float) -> str:
    return (f"[{method}] it {done_it}/{num_iterations} | {steps_per_s:,.0f} steps/s | "
            f"ep_return {_fmt(m, 'episode_return', '.3f')} | "
            f"level T {_fmt(m, 'terrain_level/teacher', '.2f')} "
            f"S {_fmt(m, 'terrain_level/student', '.2f')} | lambda {_fmt(m, 'student_ratio', '.3f')} | "
            f"kl {_fmt(m, 'kl', '.4f')} lr {_fmt(m, 'learning_rate', '.2e')} | "
            f"track {_fmt(m, 'probe/tracking_lin_vel', '.2f')} air {_fmt(m, 'probe/air_time_s', '.2f')} s "
            f"dist {_fmt(m, 'probe/episode_distance_m', '.2f')} m | "
            f"ETA {eta_min:.1f} min, next checkpoint {checkpoint_min:.1f} min")


class IterationLog:
    """One method's per-iteration records, as a context manager.

    ``<ckpt>/<method>/metrics.jsonl``: reproducible rows, continued on resume (rows past the resumed iteration
    are dropped when it opens); ``<info_dir>/timings.jsonl``: wall time, steps/s and the first iteration's
    setup / compile times (this run only); ``<info_dir>/tb``: TensorBoard; ``<info_dir>/report.html``: the
    dashboard with timings (``write_dashboard``).
    """

    def __init__(self, log_path: Path, info_dir: Path, start_iteration: int, title: str, ctrl_dt_s: float):
        self.log_path, self.info_dir, self.title, self.ctrl_dt_s = Path(log_path), Path(
            info_dir), title, ctrl_dt_s
        self.rows = [reproducible(r) for r in read_jsonl(self.log_path, max_iteration=start_iteration)]
        self.timings: list[dict] = []
        write_jsonl(self.log_path, self.rows)
        self.info_dir.mkdir(parents=True, exist_ok=True)

    def __enter__(self) -> IterationLog:
        from tensorboardX import SummaryWriter

        self.writer = SummaryWriter(str(self.info_dir / "tb"))
        self._log = self.log_path.open("a")
        self._timing = (self.info_dir / "timings.jsonl").open("w")
        return self

    def __exit__(self, *exc) -> None:
        self._log.close()
        self._timing.close()
        self.writer.close()

    def add(self, row: dict, timing: dict) -> None:
        """Append one iteration's metrics row and timing row (flushed: a crash keeps them)."""
        for f, record in ((self._log, row), (self._timing, timing)):
            f.write(json.dumps(record) + "\n")
            f.flush()
        self.rows.append(row)
        self.timings.append(timing)

    def tensorboard(self, step: int) -> None:
        """The last row's and timing's finite numbers as TensorBoard scalars at ``step``."""
        for k, v in {**self.rows[-1], **self.timings[-1]}.items():
            if isinstance(v, int | float) and math.isfinite(v):
                self.writer.add_scalar(k, v, step)

    def write_dashboard(self, eta_s: float | None = None) -> None:
        dashboard.write_dashboard(self.info_dir / "report.html", with_timings(self.rows, self.timings),
                                  self.title,
                                  eta_s=eta_s, ctrl_dt_s=self.ctrl_dt_s)

    def write_curves(self, curves_dir: Path) -> list[dict]:
        """``curves_dir/metrics.jsonl`` and ``report.html`` from the whole run log (no timings), and the final
        live dashboard; returns the rows."""
        self.rows = [reproducible(r) for r in read_jsonl(self.log_path)]
        dashboard.write_dashboard(Path(curves_dir) / "report.html", self.rows, self.title,
                                  ctrl_dt_s=self.ctrl_dt_s)
        self.write_dashboard()
        write_jsonl(Path(curves_dir) / "metrics.jsonl", self.rows)
        return self.rows


def divergence_error(method: str, iteration: int, diverged: str, log_path: Path, ckpt_dir: Path) -> str:
    """The SystemExit text when ``iteration``'s metrics are NaN / inf: the newest good
    checkpoint and the fix."""
    good = checkpoint.latest_checkpoint(ckpt_dir)
    return (f"01_train_teacher_student: [{method}] training diverged at iteration {iteration}: {diverged}. "
            f"Nothing of this iteration was saved; the newest good checkpoint is "
            f"{good if good is not None else '(none yet)'}. Fix: look at the last rows of {log_path} "
            "(reward terms, kl, learning_rate), lower --ppo.learning-rate or --ppo.desired-kl "
            f"(or the reward term that blew up), then rerun with --resume --checkpoint-dir {ckpt_dir}.")


def save_checkpoints(ckpt_dir: Path, state: TrainingState, iteration: int) -> None:
    """The full and the transfer checkpoint of ``state`` (gathered to the host first:
    every device's env batch)."""
    host_state = parallel.to_host(state)
    checkpoint.save_training_state(ckpt_dir, host_state, iteration)
    checkpoint.save_transfer_state(ckpt_dir, host_state, iteration)


# ---- what a finished method writes
def policy_metadata(state: TrainingState, seed: int, recipe: str, env_config: dict) -> dict:
    """``policy.json``'s extra keys: the training counters, seed, recipe and the env
    config it was trained in."""
    return {"iteration": int(state.iteration), "env_steps": int(state.env_steps), "seed": seed,
            "recipe": recipe,
            "env_config": to_jsonable(env_config)}


def write_policy(folder: Path, state: TrainingState, net_cfg: NetworkConfig, ppo_cfg: PPOConfig, seed: int,
                 recipe: str, env_config: dict) -> Path:
    """The deployable policy folder (``gaphl.rl.checkpoint.write_policy``) of a host ``state``."""
    import jax

    norm = state.normalizer
    return checkpoint.write_policy(folder, jax.device_get(state.params), jax.device_get(norm.mean),
                                   jax.device_get(norm.std), net_cfg, ppo_cfg.method, ppo_cfg.obs_clip,
                                   extra=policy_metadata(state, seed, recipe, env_config))


SUMMARY_KEYS = ("episode_return", "episode_length", "terrain_level/teacher", "terrain_level/student",
                "terrain_level/all", "student_ratio")


def method_result(state: TrainingState, num_iterations: int, last_row: dict, timings: Sequence[dict],
                  setup: dict,
                  devices: Sequence[Any], wall_s: float, stopped_early: bool) -> dict:
    """{"summary" (metrics.json), "timing" (run_info/summary.json), "stopped_early"} of one method.

    ``setup``: {"env_setup_s", "compile_s"}; the timing's steps/s is the newest logged one.
    """
    sps_all = [t["env_steps_per_s"] for t in timings if t.get("env_steps_per_s")]
    return {
        "summary": {"iterations": int(state.iteration), "env_steps": int(state.env_steps),
                    "complete": int(state.iteration) >= num_iterations,
                    **{k: last_row.get(k) for k in SUMMARY_KEYS}},
        "timing": {"env_steps_per_s": sps_all[-1] if sps_all else None, "env_setup_s": setup["env_setup_s"],
                   "compile_s": setup["compile_s"], "devices": [str(d) for d in devices],
                   "device_kind": devices[0].device_kind,
                   "cuda_visible_devices": os.environ.get("CUDA_VISIBLE_DEVICES"),
                   "wall_s": wall_s},
        "stopped_early": stopped_early,
    }


def plot_curves(curves_dir: Path, runs: dict[str, list[dict]]) -> None:
    """``reward.png`` (episode return) and ``terrain_level.png`` (teacher / student envs) of every method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for name, keys in (("reward", ("episode_return",)),
                       ("terrain_level", ("terrain_level/teacher", "terrain_level/student"))):
        fig, ax = plt.subplots(figsize=(7, 4))
        for method, rows in runs.items():
            for key in keys:
                pts = [(r["iteration"], r[key]) for r in rows if r.get(key) is not None]
                if pts:  # a single logged point gets a marker (a line of one point is invisible)
                    x, y = zip(*pts, strict=True)
                    ax.plot(x, y, marker="o" if len(pts) == 1 else None,
                            label=f"{method} {key.split('/')[-1]}" if len(keys) > 1 else method)
        ax.set_xlabel("iteration")
        ax.set_ylabel({"reward": "mean episode return", "terrain_level": "mean terrain level"}[name])
        ax.grid(alpha=0.3)
        what = {"reward": "no episode ended in this run", "terrain_level": "no terrain level reported"}[name]
        # not empty axes + an empty legend
        if say_if_empty(ax, bool(ax.get_legend_handles_labels()[0]), what):
            ax.legend(fontsize=8)
        fig.tight_layout()
        save_figure_atomic(fig, Path(curves_dir) / f"{name}.png", dpi=120)
        plt.close(fig)


# ---- several methods at once: one child process per device group
def changed_params(args: DataclassInstance) -> dict[str, Any]:
    """The fields of the dataclass ``args`` that differ from their defaults, as params for ``params_to_argv``;
    a nested config dataclass (``ppo``, ``network``) gives one dotted key per changed field
    (``ppo.num_envs``)."""
    changed = {}
    for f in dataclasses.fields(args):
        value = getattr(args, f.name)
        if dataclasses.is_dataclass(f.default) and dataclasses.is_dataclass(value):
            changed.update({f"{f.name}.{g.name}": getattr(value, g.name) for g in dataclasses.fields(value)
                            if getattr(value, g.name) != getattr(f.default, g.name)})
        elif value != f.default:
            changed[f.name] = value
    return changed


def child_argv(args: DataclassInstance, method: str, ckpt_root: Path, *, script: Path) -> list[str]:
    """``script``'s command line for one method's child of the dataclass ``args`` (a stage's Args with
    ``out_dir``, ``methods``, ``checkpoint_dir`` and ``worker``): only the values that differ from the
    defaults."""
    changed = {k: v for k, v in changed_params(args).items() if k != "out_dir"}
    changed.update(methods=[method], checkpoint_dir=str(ckpt_root), worker=True)
    return [sys.executable, str(Path(script).resolve()), "--out-dir", str(args.out_dir),
            *params_to_argv(to_jsonable(changed))]


def run_concurrently(commands: dict[str, list[str]], out_dir: Path, groups: list[dict[str, str]],
                     devices_per_method: int) -> dict[str, dict]:
    """Each method's command (``child_argv``) in its own child process on a free device group (a queue when
    methods outnumber groups); returns each child's ``<out_dir>/run_info/<method>/summary.json``."""
    print(f"01_train_teacher_student: {len(commands)} methods on {len(groups)} device groups of "
          f"{devices_per_method}: one process each ({', '.join(commands)})", flush=True)
    codes = parallel.run_on_device_groups(commands, groups)
    failed = {m: c for m, c in codes.items() if c not in (0, EXIT_STOPPED_EARLY)}
    if failed:
        raise SystemExit(f"01_train_teacher_student: method process(es) failed: {failed} (their "
                         f"output is above; rerun one alone with --methods METHOD to see it by itself)")
    return {m: json.loads((out_dir / RUN_INFO_DIR / m / "summary.json").read_text()) for m in commands}
