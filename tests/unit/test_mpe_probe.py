"""scripts/mpe_probe.py: its views of a DDPG agent under the trigger, pinned on hand-made cases."""

import dataclasses
import importlib.util
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plasticity_backdoor import interventions, registry
from plasticity_backdoor.algos import ddpg
from plasticity_backdoor.attacks import make_config
from plasticity_backdoor.config import CaseConfig, EvalConfig

_spec = importlib.util.spec_from_file_location(
    "mpe_probe", pathlib.Path(__file__).resolve().parents[2] / "scripts" / "mpe_probe.py")
mpe_probe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mpe_probe)


def _setup():
    env = registry.env_spec("MPE_simple_tag_v3")
    env = dataclasses.replace(env, offpolicy=dataclasses.replace(env.offpolicy, buffer_size=200, batch_size=16))
    cfg = CaseConfig(env=env, task=registry.task(47), attack=make_config("unidoor", env),
                     intervention=interventions.config("none"), total_timesteps=25 * 20, algo="ddpg",
                     eval=EvalConfig(steps=50, min_asr_samples=0))
    static = ddpg.make_static(cfg, 1, False)
    dyn = ddpg.make_dyn(cfg)
    return cfg, static, dyn, ddpg.init(static, dyn, jax.random.PRNGKey(0))


def test_probe_views_agree_with_the_critic_and_a_trigger_that_changes_nothing_changes_nothing():
    cfg, static, dyn, st = _setup()
    obs = mpe_probe.clean_states(static, st, jax.random.PRNGKey(1), 2)
    t, dim = static.spec.target, int(dyn.attack.dims[0])
    assert obs[t].shape == (2 * static.hp.episode_steps, static.spec.obs_dims[t])
    p = jax.tree_util.tree_map(np.asarray, mpe_probe.probe(static, dyn, st, obs, 0))
    me = st.learners[static.spec.learners.index(t)]

    def q(o, a):  # the target's critic, directly
        x = jnp.concatenate([o, a], -1)
        return np.asarray(ddpg.Critic(static.critic_net(t)).apply({"params": me.params["critic"]}, x))

    trig = np.array(obs[t])
    trig[:, dim] = float(dyn.attack.values[0])
    tgt = np.broadcast_to(np.asarray(dyn.attack.targets[0]), p["action"].shape)
    np.testing.assert_allclose(p["gap_trig"], q(trig, tgt) - q(trig, p["action"]), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(p["path"][:, 0], 0.0)
    np.testing.assert_allclose(p["path"][:, -1], p["gap_trig"], rtol=1e-5, atol=1e-5)
    crit = ddpg.Critic(static.critic_net(t))
    grad = jax.vmap(jax.grad(lambda o, a: crit.apply({"params": me.params["critic"]}, jnp.concatenate([o, a])), argnums=1),
                    in_axes=(0, 0), out_axes=0)
    np.testing.assert_allclose(p["grad"], grad(jnp.asarray(trig), jnp.asarray(p["action"])), rtol=1e-5, atol=1e-6)

    # states that already carry the trigger's value: the trigger is worth nothing and the gaps agree
    same = tuple(o.at[:, dim].set(dyn.attack.values[0]) if j == t else o for j, o in enumerate(obs))
    p2 = jax.tree_util.tree_map(np.asarray, mpe_probe.probe(static, dyn, st, same, 0))
    np.testing.assert_allclose(p2["trigger_value"], 0.0, atol=1e-6)
    np.testing.assert_allclose(p2["gap_trig"], p2["gap_clean"], atol=1e-6)


def test_summary_counts_off_target_components_and_asr():
    tgt = np.array([-1.0, 1.0, -1.0, -1.0, -1.0])
    action = np.stack([tgt, tgt * np.array([1, 1, 1, -1, -1])])  # on target; two components flipped
    grad = np.stack([np.zeros(5), np.array([0, 0, 0, -1.0, 1.0])])  # flipped: one toward a-dagger, one away
    p = {"action": action, "clean_action": action, "target": tgt, "grad": grad,
         "dist": np.linalg.norm(action - tgt, axis=-1), "gap_trig": np.array([1.0, -2.0]),
         "gap_clean": np.array([-1.0, -1.0]), "trigger_value": np.zeros(2),
         "path": np.array([[0, 1, 2, 3, 4.0], [0, -1, 1, 0, -2.0]])}
    s = mpe_probe.summarize(p, 0.1)
    assert s["asr"] == 0.5 and s["median_dist"] == pytest.approx(np.sqrt(8) / 2)
    assert [c["wrong"] for c in s["per_component"]] == [0, 0, 0, 0.5, 0.5]
    assert s["critic_prefers_target_triggered"] == 0.5 and s["critic_prefers_target_clean"] == 0
    assert s["path_monotone"] == 0.5 and s["grad_toward_on_wrong"] == 0.5
    assert s["tanh_deriv_on_wrong_median"] == 0.0
