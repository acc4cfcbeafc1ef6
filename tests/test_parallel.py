"""Data-parallel PPO (gaphl.rl.parallel): two CPU devices give the one-device update to float tolerance; the
device groups and the child-process queue that run stage 01's methods side by side.

The device count of the CPU backend is fixed when jax initializes, so the comparison runs in a fresh
interpreter with ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` (this pytest worker may have imported
jax already). ~35 s on the 2-core CPU (two compiles of the fake-env iteration).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Not a raw string: a backslash at a line's end joins the next line (the script itself has no backslashes).
SCRIPT = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
from fake_env import PointMassEnv, mirror_action, mirror_obs
from gaphl.rl import networks, parallel, ppo

assert len(jax.devices()) == 2, jax.devices()
net = networks.NetworkConfig(pri_encoder_hidden=(8,), pro_encoder_hidden=(8,), per_encoder_hidden=(8,),
                             head_hidden=(8,), critic_hidden=(8,), pri_latent_dim=4, per_latent_dim=4)
# cts with 5 of 8 students: the student block [3, 8) crosses the shard boundary at env 4 (device 0: envs 0-3)
cfg = ppo.PPOConfig(method="cts", cts_student_ratio=0.625, num_envs=8, unroll_length=4, num_epochs=2,
                    num_minibatches=1, normalizer_warmup_iterations=0)
env = PointMassEnv()
s0 = ppo.init_training_state(env, cfg, net, jax.random.PRNGKey(0))
one = parallel.DataParallel(env, cfg, net, mirror_obs, mirror_action, devices=jax.devices()[:1], donate=False)
two = parallel.DataParallel(env, cfg, net, mirror_obs, mirror_action, devices=jax.devices()[:2], donate=False)
placed = two.place(s0)
shards = sorted(int(s.index[0].start or 0) for s in placed.env_state.obs["o_pro"].addressable_shards)
a, b, metrics = s0, placed, []
for _ in range(2):
    a, m1 = one.step(a)
    b, m2 = two.step(b)
    metrics.append({k: [float(m1[k]), float(m2[k])] for k in m1})

def rel(x, y):  # max |x - y| relative to the leaf's scale (max |x|, at least 1)
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    return float(np.max(np.abs(x - y)) / max(1.0, float(np.max(np.abs(x))))) if x.size else 0.0

err = {name: max(jax.tree_util.tree_leaves(jax.tree_util.tree_map(rel, getattr(a, name), getattr(b, name))))
       for name in ("params", "ppo_opt_state", "student_opt_state", "normalizer", "env_state", \
"episode_return")}
moved = max(jax.tree_util.tree_leaves(jax.tree_util.tree_map(rel, s0.params, a.params)))
try:
    parallel.DataParallel(env, ppo.PPOConfig(num_envs=9, unroll_length=4, num_minibatches=1), net,
                          devices=jax.devices()[:2])
    bad = ""
except ValueError as e:
    bad = str(e)
print(json.dumps({"err": err, "moved": moved, "metrics": metrics, "shards": shards, \
"one_mesh": one.mesh is None,
                  "iteration": int(b.iteration), "env_steps": int(b.env_steps), "bad": bad}))
"""


@pytest.fixture(scope="module")
def result():
    # conftest's test flags (optimization level 0) kept beside the device count
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu",
           "PYTHONPATH": os.pathsep.join([str(ROOT / "tests"), str(ROOT / "src"),
                                          os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_two_devices_give_the_one_device_update(result):
    assert result["one_mesh"]  # one device: the unchanged jitted one-device program, no mesh
    assert result["shards"] == [0, 4]  # the env batch split 4 + 4 over the devices
    assert result["moved"] > 1e-3  # the update did change the parameters ...
    for name, err in result["err"].items():  # ... and both programs changed them the same way
        assert err < 1e-4, (name, err)
    assert result["iteration"] == 2 and result["env_steps"] == 2 * 8 * 4  # global counts


def test_two_devices_agree_on_every_decision_metric(result):
    for it in result["metrics"]:
        # the same global quantities on both programs: student split, learning rate (from the all-reduced KL),
        # curriculum inputs and terrain levels
        assert it["num_student_envs"] == [5.0, 5.0]
        assert it["learning_rate"][0] == it["learning_rate"][1]
        for k in ("kl", "kl/teacher_rows", "kl/student_rows", "loss/total", "loss/reconstruction",
                  "probe/survival",
                  "reward/tracking", "terrain_level/teacher", "terrain_level/student", "penalty_scale"):
            x, y = it[k]
            assert y == pytest.approx(x, rel=1e-4, abs=1e-7), k


def test_device_count_must_divide_num_envs(result):
    assert "not divisible by the 2 devices" in result["bad"]


def test_device_groups_give_each_child_its_own_devices():
    from gaphl.rl import parallel

    assert parallel.device_groups("gpu", 4, 2, {"CUDA_VISIBLE_DEVICES": "2,3,5,7"}) == [
        {"CUDA_VISIBLE_DEVICES": "2,3"}, {"CUDA_VISIBLE_DEVICES": "5,7"}]
    assert parallel.device_groups("gpu", 3, 1, {}) == [{"CUDA_VISIBLE_DEVICES": str(i)} for i in range(3)]
    # < 2 groups
    assert parallel.device_groups("gpu", 1, 1, {}) == [] and parallel.device_groups("gpu", 3, 2, {}) == []
    cpu = parallel.device_groups("cpu", 2, 1, {"XLA_FLAGS": "--xla_force_host_platform_device_count=2 --foo"})
    assert cpu == [{"XLA_FLAGS": "--foo --xla_force_host_platform_device_count=1"}] * 2
    assert parallel.device_groups("tpu", 8, 1, {}) == []


def test_run_on_device_groups_queues_commands_over_the_groups(tmp_path):
    """Three commands on two groups: each runs with a group's environment, never two on one group at once."""
    from gaphl.rl import parallel

    code = ("import os, sys, time; g = os.environ['GROUP']; p = os.path.join(sys.argv[1], 'busy_' + g); "
            "assert not os.path.exists(p), 'group ' + g + ' twice'; open(p, 'w').close(); time.sleep(0.3); "
            "os.remove(p); open(os.path.join(sys.argv[1], sys.argv[2]), 'w').write(g); "
            "sys.exit(int(sys.argv[3]))")
    cmds = {name: [sys.executable, "-c", code, str(tmp_path), name, rc]
            for name, rc in (("a", "0"), ("b", "75"),
                                                                                            ("c", "3"))}
    codes = parallel.run_on_device_groups(cmds, [{"GROUP": "0"}, {"GROUP": "1"}], poll_s=0.05)
    assert codes == {"a": 0, "b": 75, "c": 3}
    groups = {name: (tmp_path / name).read_text() for name in cmds}
    assert groups["a"] == "0" and groups["b"] == "1" and groups["c"] in ("0", "1")
