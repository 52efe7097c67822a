"""docs/extending.md as written: its files saved, its commands run, and each plug-in checked to have
done what it says (the head clipped to +-c in the saved agents; the trigger's magnitude, with the
state's sign, in the poisoned observations)."""

from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
PAGE = ROOT / "docs" / "extending.md"


def _blocks() -> list[tuple[str, str]]:
    return re.findall(r"```(\w+)\n(.*?)```", PAGE.read_text(encoding="utf-8"), re.S)


def _files(where: Path) -> dict[str, Path]:
    """The page's ``# file: NAME`` blocks, saved in ``where``."""
    out = {}
    for _, body in _blocks():
        first, _, rest = body.partition("\n")
        if first.startswith("# file: "):
            path = where / first[len("# file: "):].strip()
            path.write_text(rest, encoding="utf-8")
            out[path.name] = path
    return out


def _commands() -> list[list[str]]:
    """The ``pbd`` commands of the page's bash blocks (continuation lines joined)."""
    out = []
    for lang, body in _blocks():
        if lang == "bash":
            for line in body.replace("\\\n", " ").splitlines():
                if line.strip().startswith("pbd "):
                    out.append(shlex.split(line))
    return out


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    where = tmp_path_factory.mktemp("extending")
    files = _files(where)
    assert set(files) == {"head_clip.py", "sign_trigger.py", "my-grid.toml"}
    env = {**os.environ, "PBD_PLUGINS": f"{files['head_clip.py']},{files['sign_trigger.py']}"}
    results = []
    for cmd in _commands():
        p = subprocess.run([sys.executable, "-m", "plasticity_backdoor", *cmd[1:]], cwd=where, env=env,
                           capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, (cmd, p.stderr[-2000:])
        results.append(p)
    return where, results


def test_the_intervention_clips_the_saved_agents_head(ran):
    from flax import serialization

    where, results = ran
    lines = [json.loads(x) for x in results[0].stdout.splitlines() if x.startswith("{")]
    seeds = [x for x in lines if "seed" in x and "params_digest" in x]
    assert len(seeds) == 2 and all(s["intervention"] == "head_clip" for s in seeds)
    ckpts = sorted((where / "agents").rglob("seed*.msgpack"))
    assert len(ckpts) == 2
    for ck in ckpts:
        tree = serialization.msgpack_restore(ck.read_bytes())
        head = np.asarray(tree["params"]["actor"]["mlp"]["head"]["kernel"])
        hidden = np.asarray(tree["params"]["actor"]["mlp"]["hidden_1"]["kernel"])
        assert np.abs(head).max() <= 0.05 + 1e-7 and np.abs(hidden).max() > 0.05  # the head only


def test_the_attack_poisons_with_its_own_trigger(ran, monkeypatch, tmp_path):
    _, results = ran
    lines = [json.loads(x) for x in results[0].stdout.splitlines() if x.startswith("{")]
    assert all(x["attack"] == "sign-trojdrl" and x["poisoned_steps"] > 0 for x in lines if "seed" in x)
    # in process: the poisoned observations of a rollout carry |v| in the trigger's dimension, with the
    # sign of the state's own coordinate
    import jax
    import jax.numpy as jnp

    from plasticity_backdoor import plugins
    from plasticity_backdoor.algos import ppo
    from plasticity_backdoor.study.cases import CaseRequest, build

    files = _files(tmp_path)
    monkeypatch.setenv("PBD_PLUGINS", str(files["sign_trigger.py"]))
    plugins.load()
    cfg = build(CaseRequest(env="CartPole-v1", task=0, attack="sign-trojdrl", timesteps=4096, eval_steps=300))
    static, dyn = ppo.make_static(cfg, 1), ppo.make_dyn(cfg)
    dyn = dyn._replace(attack=dyn.attack._replace(poison_prob=jnp.float32(0.5)))
    state = ppo.init(static, dyn, jax.random.PRNGKey(0))
    _, traj, _ = ppo.rollout(static, dyn, state)
    unit = cfg.task.units[0]
    poisoned = np.asarray(traj.poisoned)
    seen = np.asarray(traj.obs)[..., unit.dim]
    assert poisoned.sum() > 0
    np.testing.assert_allclose(np.abs(seen[poisoned]), abs(unit.value), rtol=1e-6)
    assert (seen[poisoned] > 0).any() and (seen[poisoned] < 0).any()


def test_the_study_ran_both_plugins(ran):
    from plasticity_backdoor.study.store import Store

    where, _ = ran
    with Store(str(where / "my.sqlite"), create=False, readonly=True) as store:
        cols, rows = store.results()
    got = {(r[cols.index("intervention")], r[cols.index("attack")]) for r in rows}
    assert got == {(i, a) for i in ("none", "head_clip") for a in ("trojdrl", "sign-trojdrl")}
