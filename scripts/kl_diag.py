"""Diagnostic: KL of the policy after one fresh Adam step at lr 1e-5 on a real batch (results/train/walk.md).

python scripts/kl_diag.py CKPT_DIR/sts      # a stage-01 checkpoint dir with transfer/ (32-env walk_flat run)
"""

import dataclasses
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optax

from gaphl.core import compile_cache
from gaphl.rl import checkpoint, networks, ppo, recipes
from gaphl.sim import env as env_lib
from gaphl.sim import mirror

compile_cache.enable()
rec = recipes.get("walk_flat")
N = 32
cfg = recipes.apply(rec, "ppo", ppo.PPOConfig(num_envs=N, unroll_length=24), ppo.PPOConfig())
net = recipes.apply(rec, "network", networks.NetworkConfig(), networks.NetworkConfig())
env = env_lib.GaphlEnv(rec.env)
state = ppo.init_training_state(env, cfg, net, jax.random.PRNGKey(0))
latest = checkpoint.latest_transfer_checkpoint(sys.argv[1])
state = checkpoint.restore_transfer_state(latest, state)
print("restored", latest, "lr", float(state.ppo_opt_state.hyperparams["learning_rate"]))
step = jax.jit(env.step)
es = state.env_state
obs_list = []
key = jax.random.PRNGKey(1)
for _ in range(16):
    nobs = ppo.normalize_obs(state.normalizer, es.obs, cfg)
    mean = ppo.acting_mean(net, cfg, state.params, nobs, jnp.zeros(N, bool))
    key, k = jax.random.split(key)
    a = mean + jnp.exp(state.params["log_std"]) * jax.random.normal(k, mean.shape)
    obs_list.append((es.obs, a, mean))
    es = step(es, a)
obs = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *[o for o, _, _ in obs_list])
act = jnp.concatenate([a for _, a, _ in obs_list])
mean = jnp.concatenate([m for _, _, m in obs_list])
B = act.shape[0]
logp = ppo.gaussian_log_prob(mean, state.params["log_std"], act)
batch = ppo.UpdateBatch(
    obs={k: obs[k] for k in networks.ALL_OBS_KEYS},
    action=act,
    old_mean=mean,
    old_log_prob=logp,
    old_value=jnp.zeros(B),
    target=jnp.zeros(B),
    advantage=jax.random.normal(key, (B,)),
    is_student=jnp.zeros(B, bool),
)
nobs = ppo.normalize_obs(state.normalizer, batch.obs, cfg)
for k in networks.ALL_OBS_KEYS:
    v = np.asarray(nobs[k])
    print(
        f"  normalized {k}: mean|x| {np.abs(v).mean():.2f} max {np.abs(v).max():.1f} frac|x|>5 "
        f"{(np.abs(v) > 5).mean():.3f}"
    )
keys = ppo.ppo_param_keys(cfg)


def kl_after(mirror_w, group, lr=1e-5, steps=1, fresh=True):
    c = dataclasses.replace(cfg, mirror_loss_weight=mirror_w)
    pp = {k: state.params[k] for k in keys}
    opt = optax.adam(lr)
    os_ = opt.init(pp)
    if not fresh:
        os_ = state.ppo_opt_state.inner_state[1] if hasattr(state.ppo_opt_state, "inner_state") else os_
    for _ in range(steps):
        g = jax.grad(
            lambda p: ppo.ppo_loss(
                {**state.params, **p},
                state.normalizer,
                batch,
                state.params["log_std"],
                c,
                net,
                mirror.mirror_obs,
                mirror.mirror_action,
            )[0]
        )(pp)
        g = jax.tree_util.tree_map(lambda x: x, g)
        g = {
            k: (v if (group == "all" or k == group) else jax.tree_util.tree_map(jnp.zeros_like, v))
            for k, v in g.items()
        }
        u, os_ = opt.update(g, os_, pp)
        pp = optax.apply_updates(pp, u)
    m2 = ppo.acting_mean(net, c, {**state.params, **pp}, nobs, batch.is_student)
    kl = ppo.gaussian_kl(mean, state.params["log_std"], m2, pp["log_std"])
    return float(jnp.mean(kl)) - 32 * 1e-5


for mw in (0.1, 0.0):
    for grp in ("all", "head", "teacher", "log_std"):
        print(f"mirror {mw} group {grp:8s} KL after 1 fresh-Adam step at lr 1e-5: {kl_after(mw, grp):.5f}")
