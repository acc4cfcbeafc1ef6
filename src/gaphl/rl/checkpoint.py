"""Orbax training checkpoints and self-describing policy folders.

Training checkpoints (``<ckpt_dir>/iter_<NNNNNNNN>/``): the whole :class:`gaphl.rl.ppo.TrainingState`
(params, both optimizer states incl. the adapted learning rate, normalizer, iteration, env steps, RNG key,
env state incl. curriculum levels, episode accumulators) saved with orbax into a temporary folder that is
renamed into place once complete, so a killed run never leaves a half-written checkpoint behind.
:func:`latest_checkpoint` finds the newest complete one; :func:`restore_training_state` needs a freshly
initialized state of the same config as the structure template.

Policy folder (``<out-dir>/policies/<method>/``), readable without the training code::

    policy.json      {"format": "gaphl-policy-v1", "method", "network": NetworkConfig fields,
                      "obs_sizes": {key: D}, "obs_clip", "action_dim", "history_length",
                      "student_inputs": ["o_his", "height_noisy", "o_pro_noisy"],
                      "teacher_inputs": ["o_pro", "o_pri", "height_gt"] or [], "iteration", "env_steps"}
    weights.npz      every parameter leaf, key = "/"-joined path ("head/params/Dense_0/kernel", ...)
    normalizer.npz   "<obs key>/mean", "<obs key>/std" (D,) for the six observation keys

API for the consumers (export, eval, depth collection)::

    policy = load_policy(path)                     # -> Policy (frozen dataclass)
    a = policy.student(obs)                        # dict of raw obs (..., D) -> action mean (..., 32)
    a = policy.teacher(obs)                        # privileged teacher (ValueError for `baseline`)
    policy.student_from_normalized(o_his_n, height_noisy_n, o_pro_noisy_n)
        # pure JAX of *normalized* inputs (clip to +-obs_clip included), for jax2onnx with
        # deploy.export.normalized(fn, names, policy.obs_mean, policy.obs_std)
    policy.obs_mean[key], policy.obs_std[key]      # (D,) numpy float32
    policy.config                                  # the parsed policy.json

Normalization is ``clip((x - mean) / std, -obs_clip, obs_clip)``; the std already includes the
training-time floor (``sqrt(var + eps)``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gaphl.rl import networks

POLICY_FORMAT = "gaphl-policy-v1"
_CKPT_RE = re.compile(r"^iter_(\d{8})$")


# ----------------------------------------------------------------------------------------------
# Training checkpoints
# ----------------------------------------------------------------------------------------------
def _checkpointer():
    import orbax.checkpoint as ocp

    return ocp.StandardCheckpointer()


def save_training_state(ckpt_dir: str | os.PathLike, state: Any, iteration: int, keep: int = 2,
                        extra: Mapping[str, np.ndarray] | None = None) -> Path:
    """Save ``state`` to ``ckpt_dir/iter_<iteration>`` atomically; keep the newest ``keep`` checkpoints.
    ``extra``: arrays written beside it as ``curriculum.npz`` (inside the same atomic rename)."""
    ckpt_dir = Path(ckpt_dir).absolute()
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    final = ckpt_dir / f"iter_{iteration:08d}"
    tmp = Path(tempfile.mkdtemp(dir=ckpt_dir, prefix=f".tmp_iter_{iteration:08d}_"))
    ckptr = _checkpointer()
    ckptr.save(tmp / "state", _nonempty_leaves(jax.device_get(state)))
    ckptr.wait_until_finished()
    ckptr.close()
    if extra:
        np.savez(tmp / CURRICULUM_FILE, **{k: np.asarray(v) for k, v in extra.items()})
    (tmp / "meta.json").write_text(json.dumps({"iteration": int(iteration)}))
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    for old in list_checkpoints(ckpt_dir)[:-keep] if keep > 0 else []:
        shutil.rmtree(old, ignore_errors=True)
    return final


def list_checkpoints(ckpt_dir: str | os.PathLike) -> list[Path]:
    """Complete checkpoints in ``ckpt_dir``, oldest first."""
    ckpt_dir = Path(ckpt_dir)
    if not ckpt_dir.is_dir():
        return []
    found = [p for p in ckpt_dir.iterdir() if _CKPT_RE.match(p.name) and (p / "meta.json").is_file()]
    return sorted(found, key=lambda p: p.name)


def latest_checkpoint(ckpt_dir: str | os.PathLike) -> Path | None:
    """Newest complete checkpoint folder, or None."""
    found = list_checkpoints(ckpt_dir)
    return found[-1] if found else None


def restore_training_state(path: str | os.PathLike, template: Any) -> Any:
    """Restore a state saved by :func:`save_training_state`; ``template`` gives structure, shapes, dtypes."""
    path = Path(path).absolute()
    if not (path / "meta.json").is_file() or not (path / "state").is_dir():
        raise FileNotFoundError(
            f"{path} is not a complete gaphl training checkpoint (missing meta.json or state/); "
            "delete it and resume from an older one, or start without --resume"
        )
    abstract = {
        k: jax.ShapeDtypeStruct(np.shape(x), np.asarray(x).dtype)
        for k, x in _nonempty_leaves(template).items()
    }
    ckptr = _checkpointer()
    try:
        restored = ckptr.restore(path / "state", abstract)
    except Exception as e:  # orbax raises various types for shape/structure mismatches
        raise ValueError(
            f"cannot restore {path}: {e}. The checkpoint was written with a different config "
            "(num_envs, network sizes, method); resume with the same config or start a fresh out dir"
        ) from e
    finally:
        ckptr.close()
    # Rebuild the template's tree: restored leaves by index, zero-size leaves (never saved) from the template.
    leaves, treedef = jax.tree_util.tree_flatten(template)
    out = [jnp.asarray(restored[f"leaf_{i:05d}"]) if np.size(x) else jnp.asarray(x)
           for i, x in enumerate(leaves)]
    return jax.tree_util.tree_unflatten(treedef, out)


ENV_FIELDS = ("env_state", "episode_return", "episode_length")
"""TrainingState fields that belong to the env batch (left out of transfer checkpoints)."""


CURRICULUM_FILE = "curriculum.npz"
"""Beside a transfer checkpoint's state: every env's terrain type and level at the save (``terrain_type``,
``terrain_level`` (N,) int32), so a run carried to another machine goes on at the levels it had earned
(:func:`transfer_curriculum`) instead of restarting the terrain curriculum."""


def curriculum_arrays(state: Any) -> dict[str, np.ndarray] | None:
    """The env batch's terrain types and levels (host numpy), None for an env without a terrain curriculum."""
    info = getattr(getattr(state, "env_state", None), "info", None) or {}
    if "terrain_type" not in info or "terrain_level" not in info:
        return None
    return {k: np.asarray(jax.device_get(info[k]), np.int32) for k in ("terrain_type", "terrain_level")}


def transfer_curriculum(path: str | os.PathLike) -> dict[str, np.ndarray] | None:
    """The :data:`CURRICULUM_FILE` of transfer checkpoint ``path`` (None if it has none: older checkpoints);
    a file that does not hold two equal-length int arrays is an error naming it."""
    f = Path(path) / CURRICULUM_FILE
    if not f.is_file():
        return None
    with np.load(f) as z:
        out = {k: np.asarray(z[k]) for k in z.files}
    types, levels = out.get("terrain_type"), out.get("terrain_level")
    if set(out) != {"terrain_type", "terrain_level"} or types.shape != levels.shape or types.ndim != 1 \
            or types.size == 0:
        raise ValueError(f"{f}: expected terrain_type and terrain_level, (N,) each; got "
                         f"{ {k: v.shape for k, v in out.items()} }")
    return out


def curriculum_from_level_means(terrain_types: Sequence[str], level_means: Mapping[str, float], num_envs: int,
                                seed: int = 0) -> dict[str, np.ndarray]:
    """:data:`CURRICULUM_FILE`'s arrays rebuilt from logged per-type mean levels (``terrain_level/<type>`` of
    a metrics row), for a transfer checkpoint that predates the file: env i on ``terrain_types[i mod K]`` (the
    env draws its type uniformly from that tuple, so a repeated type keeps its weight), and on each type the
    levels floor(m) and floor(m) + 1 in the shares that give its mean m (rounded to whole envs), in a seeded
    order. Only the means are logged, so the spread within a type is not restored: the curriculum demotes the
    envs placed above what the policy can do within one episode. A type without a mean is an error."""
    from gaphl.sim import terrain as T

    missing = sorted({t for t in terrain_types if t not in level_means})
    if missing or num_envs < 1:
        raise ValueError(f"curriculum_from_level_means: no mean level for {missing}" if missing
                         else f"curriculum_from_level_means: num_envs {num_envs} < 1")
    names = [terrain_types[i % len(terrain_types)] for i in range(num_envs)]
    types = np.asarray([T.TERRAIN_TYPES.index(t) for t in names], np.int32)
    levels = np.zeros(num_envs, np.int32)
    rng = np.random.default_rng(seed)
    for name in dict.fromkeys(terrain_types):
        envs = np.flatnonzero(np.asarray(names) == name)
        mean = float(np.clip(level_means[name], 0, T.NUM_LEVELS - 1))
        low = int(np.floor(mean))
        n_high = int(round((mean - low) * envs.size))
        levels[envs] = low
        levels[rng.permutation(envs)[:n_high]] = min(low + 1, T.NUM_LEVELS - 1)
    return {"terrain_type": types, "terrain_level": levels}


def _transfer_part(state: Any) -> dict:
    return {f.name: getattr(state, f.name) for f in dataclasses.fields(state) if f.name not in ENV_FIELDS}


def save_transfer_state(ckpt_dir: str | os.PathLike, state: Any, iteration: int, keep: int = 1) -> Path:
    """Save the env-independent part of a TrainingState (networks, optimizers incl. the adapted learning rate,
    normalizer, counters, RNG key, curricula) to ``ckpt_dir/transfer/iter_<iteration>``: a few MB instead of
    the full state's env batch, so it travels between machines and can start another recipe's env
    (:func:`restore_transfer_state`), plus the env batch's terrain levels (:data:`CURRICULUM_FILE`). Atomic
    like :func:`save_training_state`."""
    return save_training_state(Path(ckpt_dir) / "transfer", _transfer_part(state), iteration, keep=keep,
                               extra=curriculum_arrays(state))


def latest_transfer_checkpoint(ckpt_dir: str | os.PathLike) -> Path | None:
    return latest_checkpoint(Path(ckpt_dir) / "transfer")


def restore_transfer_state(path: str | os.PathLike, state: Any) -> Any:
    """``state`` (a fresh TrainingState: its env batch is kept) with every other field from the transfer
    checkpoint ``path``."""
    restored = restore_training_state(path, _transfer_part(state))
    return state.replace(**restored)


def warm_start_from_policy(policy_dir: str | os.PathLike, state: Any) -> Any:
    """``state`` (a fresh TrainingState) with the networks and observation normalizer of a policy folder and
    its iteration / env-step counters; optimizers, RNG and curricula stay fresh. The fallback when a run's
    transfer checkpoint is lost but its policy folder survived (e.g. a file too large to come back from a GPU
    machine)."""
    policy = load_policy(policy_dir)
    params = dict(state.params)
    for k, v in policy.params.items():
        params[k] = jax.tree_util.tree_map(jnp.asarray, v)
    norm = state.normalizer
    n = int(policy.config.get("env_steps", 0)) or 1
    mean = {k: jnp.asarray(policy.obs_mean[k]) for k in norm.mean}
    std = {k: jnp.asarray(policy.obs_std[k]) for k in norm.std}
    var = {k: jnp.maximum(std[k] ** 2 - norm.std_eps, 0.0) * n for k in std}
    count = norm.count.replace(hi=jnp.zeros_like(norm.count.hi), lo=jnp.full_like(norm.count.lo, n)) \
        if hasattr(norm.count, "replace") else jnp.full_like(norm.count, n)
    norm = norm.replace(mean=mean, std=std, summed_variance=var, count=count)
    it = int(policy.config.get("iteration", 0))
    return state.replace(params=params, normalizer=norm, iteration=jnp.int32(it),
                         env_steps=jnp.int32(int(policy.config.get("env_steps", 0))))


def _nonempty_leaves(tree: Any) -> dict[str, np.ndarray]:
    """The tree's leaves as a flat {"leaf_<index>": array} dict without zero-size arrays (orbax refuses them;
    e.g. MJX data's ``act`` for a model without actuator activations). Index = position in tree_flatten."""
    leaves = jax.tree_util.tree_leaves(tree)
    return {f"leaf_{i:05d}": np.asarray(x) for i, x in enumerate(leaves) if np.size(x)}


# ----------------------------------------------------------------------------------------------
# Policy folders
# ----------------------------------------------------------------------------------------------
def _named_leaves(tree: Mapping, prefix: str = ""):
    """(``a/b/c`` name, leaf) of a nested mapping, depth first."""
    for k, v in tree.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            yield from _named_leaves(v, name + "/")
        else:
            yield name, v


def _flatten(tree: Mapping) -> dict[str, np.ndarray]:
    return {name: np.asarray(v, np.float32) for name, v in _named_leaves(tree)}


def _unflatten(flat: Mapping[str, np.ndarray]) -> dict:
    tree: dict = {}
    for name, v in flat.items():
        node = tree
        *parents, leaf = name.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = jnp.asarray(v)
    return tree


def write_policy(folder: str | os.PathLike, params: Mapping, obs_mean: Mapping[str, Any],
                 obs_std: Mapping[str, Any],
                 net_cfg: networks.NetworkConfig, method: str, obs_clip: float,
                 extra: Mapping | None = None) -> Path:
    """Write a self-describing policy folder (see the module docstring) atomically.

    ``params`` is the full parameter tree of :func:`gaphl.rl.networks.init_params`; for `baseline` the teacher
    part is dropped. ``obs_mean``/``obs_std`` are (D,) per observation key.
    """
    folder = Path(folder).absolute()
    folder.parent.mkdir(parents=True, exist_ok=True)
    keep = dict(params) if method != "baseline" else {k: v for k, v in params.items() if k != "teacher"}
    weights = _flatten(keep)
    norm = {}
    for k in networks.ALL_OBS_KEYS:
        norm[f"{k}/mean"] = np.asarray(obs_mean[k], np.float32)
        norm[f"{k}/std"] = np.asarray(obs_std[k], np.float32)
    for name, v in {**weights, **norm}.items():
        if not np.all(np.isfinite(v)):
            raise ValueError(f"refusing to write policy {folder}: {name} contains NaN/inf "
                             "(training diverged)")
    obs_sizes = {k: int(norm[f"{k}/mean"].shape[-1]) for k in networks.ALL_OBS_KEYS}
    config = {
        "format": POLICY_FORMAT,
        "method": method,
        "network": net_cfg.to_json_dict(),
        "obs_sizes": obs_sizes,
        "obs_clip": float(obs_clip),
        "action_dim": net_cfg.action_dim,
        "history_length": obs_sizes["o_his"] // obs_sizes["o_pro"],
        "student_inputs": list(networks.STUDENT_KEYS),
        "teacher_inputs": list(networks.TEACHER_KEYS) if method != "baseline" else [],
        **dict(extra or {}),
    }
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".tmp_{folder.name}_"))
    np.savez(tmp / "weights.npz", **weights)
    np.savez(tmp / "normalizer.npz", **norm)
    (tmp / "policy.json").write_text(json.dumps(config, indent=2, sort_keys=True))
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(tmp, folder)
    return folder


@dataclasses.dataclass(frozen=True)
class Policy:
    """A loaded policy folder: pure JAX action-mean functions of raw observation dicts."""

    config: dict
    net_cfg: networks.NetworkConfig
    params: dict
    obs_mean: dict[str, np.ndarray]
    obs_std: dict[str, np.ndarray]

    @property
    def obs_clip(self) -> float:
        return float(self.config["obs_clip"])

    @property
    def has_teacher(self) -> bool:
        return "teacher" in self.params

    def normalize(self, obs: Mapping[str, jax.Array]) -> dict:
        """Normalize the observation keys present in ``obs``."""
        c = self.obs_clip
        return {k: jnp.clip((jnp.asarray(x) - self.obs_mean[k]) / self.obs_std[k], -c, c)
                for k, x in obs.items() if k in self.obs_mean}

    def student_from_normalized(self, o_his: jax.Array, height_noisy: jax.Array,
                                o_pro_noisy: jax.Array) -> jax.Array:
        """Deployable policy on normalized inputs (clip to +-obs_clip applied here): (..., D) -> (..., 32)."""
        c = self.obs_clip
        nobs = {"o_his": jnp.clip(o_his, -c, c), "height_noisy": jnp.clip(height_noisy, -c, c),
                "o_pro_noisy": jnp.clip(o_pro_noisy, -c, c)}
        return networks.student_mean(self.net_cfg, self.params, nobs)

    def student(self, obs: Mapping[str, jax.Array]) -> jax.Array:
        """Raw ``o_his``, ``height_noisy``, ``o_pro_noisy`` (..., D) -> action mean (..., 32)."""
        return networks.student_mean(self.net_cfg, self.params,
                                     self.normalize({k: obs[k] for k in networks.STUDENT_KEYS}))

    def teacher(self, obs: Mapping[str, jax.Array]) -> jax.Array:
        """Raw ``o_pro``, ``o_pri``, ``height_gt`` (..., D) -> teacher action mean (..., 32)."""
        if not self.has_teacher:
            raise ValueError(f"policy method {self.config['method']!r} has no teacher")
        return networks.teacher_mean(self.net_cfg, self.params,
                                     self.normalize({k: obs[k] for k in networks.TEACHER_KEYS}))

    def actor(self, kind: str) -> tuple[tuple, Any, dict]:
        """The ``kind`` (student / teacher) action mean with this policy's numbers as an argument, so that one
        compiled program serves every policy of the same shape: (key, fn, arrays) with ``fn(arrays, raw obs)
        == self.student(obs)`` (or ``teacher``); ``arrays`` holds only the weights and statistics that actor
        reads (a baseline without a teacher shares its student's program). Policies with equal ``key``
        (kind, network config, obs clip, array shapes) give the same ``fn`` program."""
        if kind not in ("student", "teacher"):
            raise ValueError(f"actor kind {kind!r}: student or teacher")
        if kind == "teacher" and not self.has_teacher:
            raise ValueError(f"policy method {self.config['method']!r} has no teacher")
        keys = networks.STUDENT_KEYS if kind == "student" else networks.TEACHER_KEYS
        arrays = {"params": {k: self.params[k] for k in (kind, "head")},  # what the actor reads, no more
                  "obs_mean": {k: self.obs_mean[k] for k in keys},
                  "obs_std": {k: self.obs_std[k] for k in keys}}
        shapes = tuple((jax.tree_util.keystr(p), np.shape(x))
                       for p, x in jax.tree_util.tree_leaves_with_path(arrays))
        key = (kind, json.dumps(self.net_cfg.to_json_dict(), sort_keys=True), self.obs_clip, shapes)
        skeleton = dataclasses.replace(self, params={}, obs_mean={}, obs_std={})

        def fn(a: dict, obs: Mapping[str, jax.Array]) -> jax.Array:
            return getattr(dataclasses.replace(skeleton, **a), kind)(obs)
        return key, fn, arrays


def load_policy(path: str | os.PathLike) -> Policy:
    """Load a policy folder written by :func:`write_policy`."""
    path = Path(path)
    cfg_file = path / "policy.json"
    if not cfg_file.is_file():
        raise FileNotFoundError(f"{cfg_file} not found: {path} is not a gaphl policy folder (run stage "
                                "01_train_teacher_student)")
    try:
        config = json.loads(cfg_file.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(
            f"{cfg_file} is not valid JSON ({e}); re-run stage 01 to rewrite the policy folder") from e
    if config.get("format") != POLICY_FORMAT:
        raise ValueError(f"{cfg_file}: format {config.get('format')!r}, expected {POLICY_FORMAT!r}")
    try:
        with np.load(path / "weights.npz") as w:
            weights = {k: w[k] for k in w.files}
        with np.load(path / "normalizer.npz") as n:
            norm = {k: n[k] for k in n.files}
    # np.load of a non-npz file suggests allow_pickle: not the problem here
    except (OSError, ValueError) as e:
        reason = "not a numpy .npz archive" if "pickle" in str(e) else str(e)
        raise ValueError(f"{path}: weights.npz / normalizer.npz missing or corrupt ({reason}); "
                         "re-run stage 01") from e
    net_cfg = networks.NetworkConfig.from_json_dict(config["network"])
    params = _unflatten(weights)
    obs_mean = {k: norm[f"{k}/mean"] for k in networks.ALL_OBS_KEYS}
    obs_std = {k: norm[f"{k}/std"] for k in networks.ALL_OBS_KEYS}
    # Check the weights against the config: rebuild the tree from the config and compare shapes.
    sizes = config["obs_sizes"]
    # shapes only (eval_shape): a real init runs every initializer op by op, seconds on the CPU per load
    ref = jax.eval_shape(lambda: networks.init_params(
        net_cfg, {k: jnp.zeros((sizes[k],)) for k in networks.ALL_OBS_KEYS}, jax.random.PRNGKey(0)))
    if not params.get("teacher"):
        ref.pop("teacher")
    ref_shapes = {k: tuple(v.shape) for k, v in _named_leaves(ref)}
    got_shapes = {k: v.shape for k, v in weights.items()}
    if ref_shapes != got_shapes:
        diff = sorted(set(ref_shapes.items()) ^ set(got_shapes.items()))[:4]
        raise ValueError(f"{path}/weights.npz does not match policy.json's network config (e.g. {diff}); "
                         "re-run stage 01")
    return Policy(config=config, net_cfg=net_cfg, params=params, obs_mean=obs_mean, obs_std=obs_std)
