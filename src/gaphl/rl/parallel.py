"""Data-parallel PPO over several devices of one host (or of several hosts after
``jax.distributed.initialize``).

One method, ``num_envs`` (the global count) split evenly over a 1-D mesh of ``devices`` with axis ``"data"``:
the env batch (``TrainingState.env_state``, ``episode_return``, ``episode_length``) is sharded on its env
axis, parameters, optimizer states, the observation normalizer, counters, curricula and the PRNG key are
replicated. The per-device body is :func:`gaphl.rl.ppo.make_train_iteration` with ``axis_name="data"`` under
``jax.shard_map`` (gradients ``pmean``-ed, normalizer and metrics reduced over all envs: see its docstring).

One device is the plain ``jax.jit`` of the one-device program, unchanged (bit-identical to training without
this module). Minibatches with N > 1 are drawn per device (each device permutes its own shard with the same
key), so only ``num_minibatches=1`` gives the one-device update to float tolerance; other settings give an
equally valid but different minibatch draw (tests/test_parallel.py).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from gaphl.rl import networks, ppo

AXIS = "data"
"""Mesh axis name of the env (data) dimension."""


def maybe_initialize_distributed() -> bool:
    """``jax.distributed.initialize()`` when ``JAX_COORDINATOR_ADDRESS`` is set (a multi-host run; JAX reads
    the address, ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID`` from the environment). Returns whether it
    ran."""
    if not os.environ.get("JAX_COORDINATOR_ADDRESS"):
        return False
    jax.distributed.initialize()
    return True


def state_specs(state: ppo.TrainingState, num_envs: int) -> ppo.TrainingState:
    """PartitionSpecs of a TrainingState: env-batched leaves on ``AXIS``, the rest replicated."""
    def env_spec(x):
        if getattr(x, "ndim", 0) < 1 or x.shape[0] != num_envs:
            raise ValueError(f"env state leaf of shape {getattr(x, 'shape', ())} has no leading env axis of "
                             f"{num_envs}; data-parallel training needs every env-state leaf batched "
                             "over the envs")
        return P(AXIS)

    return ppo.TrainingState(
        params=P(), ppo_opt_state=P(), student_opt_state=P(), normalizer=P(), iteration=P(), env_steps=P(),
        key=P(),
        env_state=jax.tree_util.tree_map(env_spec, state.env_state),
        episode_return=P(AXIS), episode_length=P(AXIS), curriculum_progress=P(), gate_open_iteration=P(),
    )


def _expand(specs, tree):
    """The prefix tree ``specs`` broadcast to every leaf of ``tree``."""
    return jax.tree_util.tree_map(lambda s, sub: jax.tree_util.tree_map(lambda _: s, sub), specs, tree,
                                  is_leaf=lambda x: isinstance(x, P))


class DataParallel:
    """A jitted ``step(state) -> (state, metrics)`` over ``devices`` and ``place(state)`` that puts a (host or
    one-device) state onto them. With one device: ``jax.jit(make_train_iteration(...))`` and the identity."""

    def __init__(self, env, cfg: ppo.PPOConfig, net_cfg: networks.NetworkConfig, mirror_obs_fn=None,
                 mirror_action_fn=None, devices: Sequence | None = None, donate: bool = True):
        self.devices = list(devices if devices is not None else jax.devices()[:1])
        self.num_devices = len(self.devices)
        self.cfg = cfg
        n = self.num_devices
        if cfg.num_envs % n:
            raise ValueError(f"num_envs = {cfg.num_envs} is not divisible by the {n} devices")
        donate_argnums = (0,) if donate else ()
        if n == 1:
            self.mesh = None
            self.step: Callable = jax.jit(ppo.make_train_iteration(env, cfg, net_cfg, mirror_obs_fn,
                                                                   mirror_action_fn),
                                          donate_argnums=donate_argnums)
            return
        self.mesh = Mesh(np.array(self.devices), (AXIS,))
        self._body = ppo.make_train_iteration(env, cfg, net_cfg, mirror_obs_fn, mirror_action_fn,
                                              axis_name=AXIS, num_shards=n)
        self._donate_argnums = donate_argnums
        self._compiled = None
        self.step = self._step

    def _build(self, state):
        specs = state_specs(state, self.cfg.num_envs)
        sharded = jax.shard_map(self._body, mesh=self.mesh, in_specs=(specs,), out_specs=(specs, P()),
                                check_vma=False)
        self._compiled = jax.jit(sharded, donate_argnums=self._donate_argnums)
        self._shardings = _expand(jax.tree_util.tree_map(lambda s: NamedSharding(self.mesh, s), specs,
                                                         is_leaf=lambda x: isinstance(x, P)), state)

    def place(self, state: ppo.TrainingState) -> ppo.TrainingState:
        """``state`` on the devices (env batch split, the rest replicated); one device: unchanged. Across
        hosts every process passes the same full state (the same seed gives it) and keeps its own devices'
        part."""
        if self.mesh is None:
            return state
        if self._compiled is None:
            self._build(state)
        if jax.process_count() == 1:
            return jax.device_put(state, self._shardings)
        host = jax.device_get(state)
        return jax.tree_util.tree_map(
            lambda x, sh: jax.make_array_from_callback(np.shape(x), sh, lambda idx, x=x: np.asarray(x)[idx]),
            host, self._shardings)

    def compile(self, state: ppo.TrainingState) -> Callable:
        """Compile ``step`` for ``state``'s signature now (ahead of the first call, so the caller can time the
        compile apart from the first iteration); returns the compiled step, also stored as ``self.step``."""
        if self.mesh is not None and self._compiled is None:
            self._build(state)
        fn = self.step if self.mesh is None else self._compiled
        self.step = fn.lower(state).compile()
        return self.step

    def _step(self, state):
        if self._compiled is None:
            self._build(state)
        return self._compiled(state)


def to_host(tree):
    """``tree`` as host (numpy) arrays; across hosts an all-gather first (every process must call it)."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def agree(flag: bool) -> bool:
    """Process 0's ``flag`` on every process (a stop decision all hosts must take together)."""
    if jax.process_count() == 1:
        return flag
    from jax.experimental import multihost_utils

    return bool(multihost_utils.broadcast_one_to_all(np.asarray(flag)))


# ----------------------------------------------------------------------------------------------
# Several programs side by side: one child process per device group
# ----------------------------------------------------------------------------------------------
def probe_local_devices() -> tuple[str, int]:
    """(platform, local device count) from a throwaway process, so this one never claims the GPUs its children
    need (JAX preallocates GPU memory on every visible device at its first device query)."""
    r = subprocess.run([sys.executable, "-c",
                        "import jax; d = jax.local_devices(); print(d[0].platform, len(d))"],
                       capture_output=True, text=True, env=os.environ.copy())
    if r.returncode != 0:
        return "unknown", 1
    platform, n = r.stdout.split()[-2:]
    return platform, int(n)


def device_groups(platform: str, num_devices: int, per_method: int, environ: dict) -> list[dict[str, str]]:
    """Environment overrides that give each child process its own ``per_method`` devices ([] if fewer than two
    groups fit or the platform has no per-process device selection here)."""
    groups = num_devices // per_method
    if groups < 2:
        return []
    if platform in ("gpu", "cuda"):
        visible = environ.get("CUDA_VISIBLE_DEVICES", "")
        ids = [v for v in visible.split(",") if v] or [str(i) for i in range(num_devices)]
        return [{"CUDA_VISIBLE_DEVICES": ",".join(ids[g * per_method:(g + 1) * per_method])}
                for g in range(groups)]
    if platform == "cpu":  # host-platform "devices" (tests): each child gets per_method of them
        flags = [f for f in environ.get("XLA_FLAGS", "").split()
                 if "xla_force_host_platform_device_count" not in f]
        return [{"XLA_FLAGS": " ".join([*flags, f"--xla_force_host_platform_device_count={per_method}"])}
                for _ in range(groups)]
    return []


def run_on_device_groups(commands: Mapping[str, list[str]], groups: Sequence[Mapping[str, str]],
                         poll_s: float = 0.5) -> dict[str, int]:
    """Run each named command (argv) in a child process with one group's environment overrides, at most one
    child per group at a time, in order; returns the exit codes. Children share this process's stdout/stderr
    and process group (a runner that kills the group stops them too)."""
    pending, running, codes = list(commands), {}, {}
    free = list(range(len(groups)))
    while pending or running:
        while pending and free:
            name, g = pending.pop(0), free.pop(0)
            running[name] = (subprocess.Popen(commands[name], env={**os.environ, **groups[g]}), g)
        time.sleep(poll_s)
        for name, (proc, g) in list(running.items()):
            if proc.poll() is not None:
                codes[name] = proc.returncode
                free.append(g)
                del running[name]
    return codes
