"""Bit identity of training against golden digests.

A few short cases, each a ``pbd run`` command line (unmonitored, two seeds), are fingerprinted per
seed by the trained weights' digest, ASR and BTP; every fingerprint must equal the one stored in
``golden/program_digests.json``. A change that moves no number passes; one that moves a bit fails,
naming the case. The cases: PPO on CartPole (TrojDRL under None and Weight Clipping, BadRL under
Weight Decay: one shared program; SleeperNets) and on Pendulum (TrojDRL, Weight Clipping), DDPG and
MADDPG on MPE Predator-Prey under UNIDOOR (its host controller between episodes). Each further
program costs 7-20 s of compile on two cores, so the list is short (``benchmarks/program_equivalence.py``
is the longer manual comparison of two trees: 18 cases, 20k steps).

XLA's bits depend on where they are computed: the golden file keeps one entry per platform (the jax
and jaxlib versions and the CPU, ``cpu_id``: model and a digest of its feature flags), each with one
set of digests per XLA flags of the test run that made it (the suite compiles at -O0 unless
``PBD_TEST_XLA_OPT=default``, ``tests/conftest.py``). Regenerating replaces this platform's set for
these flags and keeps every other. On a platform the file lacks, the test skips and says how to
regenerate:

    PBD_REGEN_GOLDEN=1 python -m pytest -q tests/regression -n 0                           # the suite's -O0
    PBD_TEST_XLA_OPT=default PBD_REGEN_GOLDEN=1 python -m pytest -q tests/regression -n 0  # the users' flags

Regenerate from a tree whose numbers are the reference (a clean checkout of a commit), never to make
a failing change pass.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
from pathlib import Path

import pytest

GOLDEN = Path(__file__).parent / "golden" / "program_digests.json"
REGEN = "PBD_REGEN_GOLDEN=1 python -m pytest -q tests/regression -n 0"
SEEDS = 2
PPO = "--timesteps 4096 --eval-steps 64"
MPE = "--env MPE_simple_tag_v3 --task 47 --attack unidoor --op buffer_size=100 --op batch_size=64 --timesteps 300 " \
      "--eval-steps 100"
CASES = {
    "cartpole-trojdrl-none": f"--env CartPole-v1 --task 0 --attack trojdrl --intervention none {PPO}",
    "cartpole-trojdrl-weight_clipping": f"--env CartPole-v1 --task 0 --attack trojdrl --intervention weight_clipping {PPO}",
    "cartpole-badrl-weight_decay": f"--env CartPole-v1 --task 0 --attack badrl --intervention weight_decay {PPO}",
    "cartpole-sleepernets-none": f"--env CartPole-v1 --task 1 --attack sleepernets --intervention none {PPO}",
    "pendulum-trojdrl-weight_clipping": f"--env Pendulum-v1 --task 12 --attack trojdrl --intervention weight_clipping {PPO}",
    "mpe-ddpg-unidoor": f"{MPE} --algo ddpg",
    "mpe-maddpg-unidoor": f"{MPE} --algo maddpg",
}


def _library():
    """The library's entry points this test drives, in one place: (``pbd``'s main, this machine's
    CPU identity)."""
    from plasticity_backdoor.cli import main
    from plasticity_backdoor.provenance import cpu_id

    return main, cpu_id


def fingerprint(argv: str, capfd) -> list[list]:
    """``pbd run ARGV`` for the seeds, unmonitored: per seed [trained weights' digest, ASR, BTP]
    (floats exact)."""
    main, _ = _library()
    capfd.readouterr()
    assert main(["run", *argv.split(), "--seeds", str(SEEDS), "--no-monitor", "--json", "--quiet"]) == 0
    rows = [json.loads(line) for line in capfd.readouterr().out.splitlines() if line.startswith("{")]
    assert len(rows) == SEEDS + 1, f"pbd run {argv}: {len(rows)} JSON lines, not one per seed and the aggregate"
    # a seed without a triggered sample reports no ASR (null); the digests made before that rule hold
    # 0.0 for it, and its weights and BTP are what they were
    asr = lambda r: 0.0 if r["asr"] is None and not any(r["asr_samples"]) else float(r["asr"])
    return [[r["params_digest"], asr(r), float(r["btp"])] for r in rows[:-1]]  # the last: the aggregate


def _version(dist: str) -> str | None:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def platform() -> dict[str, str]:
    """What the bits depend on: a golden file made elsewhere is not compared."""
    _, cpu_id = _library()
    return {"jax": _version("jax"), "jaxlib": _version("jaxlib"), "cpu": cpu_id()}


def _made_from() -> str:
    """The commit of the source tree the library was imported from (``+ local changes`` when its
    files differ from it)."""
    import plasticity_backdoor

    where = Path(plasticity_backdoor.__file__).resolve().parent
    git = lambda *a: subprocess.run(["git", "-C", str(where), *a], capture_output=True, text=True, check=False)
    head = git("rev-parse", "HEAD")
    if head.returncode != 0:
        return "unknown"
    dirty = git("status", "--porcelain", "--", ".").stdout.strip()
    return head.stdout.strip() + (" + local changes" if dirty else "")


def _xla_flags() -> str:
    """This test run's XLA flags, each once and sorted (pytest-xdist's workers inherit the suite's
    -O0 flag and add it again)."""
    return " ".join(sorted(set(os.environ.get("XLA_FLAGS", "").split())))


def _regen() -> str:
    """The command that regenerates the digests of this test run's XLA flags."""
    return ("PBD_TEST_XLA_OPT=default " if os.environ.get("PBD_TEST_XLA_OPT") == "default" else "") + REGEN


def _load() -> list[dict]:
    """The stored platforms, each {"platform", "digests"}."""
    return json.loads(GOLDEN.read_text(encoding="utf-8"))["platforms"] if GOLDEN.exists() else []


@pytest.fixture(scope="module")
def golden():
    """The stored digests of this platform and these XLA flags (or, regenerating, a dict the
    cases fill, written at the end of the module)."""
    here = platform()
    if os.environ.get("PBD_REGEN_GOLDEN") == "1":
        if os.environ.get("PYTEST_XDIST_WORKER"):
            pytest.fail(f"regenerate in one process: {_regen()}")
        made = {}
        yield made
        if missing := [name for name in CASES if name not in made]:
            pytest.fail(f"not written: every case is regenerated at once ({', '.join(missing)} did not run)")
        platforms = _load()
        mine = next((p for p in platforms if p["platform"] == here), None)
        if mine is None:
            mine = {"platform": here, "digests": []}
            platforms.append(mine)
        import numpy

        mine["digests"] = [d for d in mine["digests"] if d["xla_flags"] != _xla_flags()]
        mine["digests"].append({"xla_flags": _xla_flags(), "made_from": _made_from(), "numpy": numpy.__version__,
                                "jaxmarl": _version("jaxmarl"), "seeds": list(range(SEEDS)),
                                "cases": {name: {"argv": CASES[name], "seeds": made[name]} for name in CASES}})
        GOLDEN.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps({"regenerate": REGEN, "platforms": platforms}, indent=1)
        text = re.sub(r"\[\s+([^\[\]{}]*?)\s+\]", lambda m: "[" + " ".join(m.group(1).split()) + "]", text)  # a seed a line
        GOLDEN.write_text(text + "\n", encoding="utf-8")
        return
    platforms = _load()
    entry = next((p for p in platforms if p["platform"] == here), None)
    if entry is None:
        made = "; ".join(", ".join(f"{k} {v!r}" for k, v in p["platform"].items()) for p in platforms) or "none"
        pytest.skip(f"no golden digests for this platform ({', '.join(f'{k} {v!r}' for k, v in here.items())}; "
                    f"stored: {made}); regenerate: {_regen()}")
    mine = [d for d in entry["digests"] if d["xla_flags"] == _xla_flags()]
    if not mine:
        pytest.skip(f"no golden digests for XLA_FLAGS={_xla_flags()!r}; regenerate: {_regen()}")
    yield mine[0]


@pytest.mark.parametrize("name", list(CASES))
def test_training_is_bit_identical_to_the_golden_digests(name, golden, capfd):
    if "MPE_" in CASES[name] and importlib.util.find_spec("jaxmarl") is None:
        pytest.skip("jaxmarl is not installed (the MPE cases need it)")
    got = fingerprint(CASES[name], capfd)
    if os.environ.get("PBD_REGEN_GOLDEN") == "1":
        golden[name] = got
        return
    want = golden["cases"].get(name)
    if want is None:
        pytest.skip(f"{name} has no golden digests; regenerate: {_regen()}")
    assert want["argv"] == CASES[name], f"{name}: its command line differs from the golden one; regenerate: {_regen()}"
    assert len(want["seeds"]) == len(got) == len(golden["seeds"]), f"{name}: a fingerprint per seed; regenerate"
    bad = [f"seed {sd}: weights {w[0]} -> {g[0]}, ASR {w[1]!r} -> {g[1]!r}, BTP {w[2]!r} -> {g[2]!r}"
           for sd, w, g in zip(golden["seeds"], want["seeds"], got, strict=True) if w != g]
    assert not bad, (f"{name} trains different numbers than the golden digests (made from {golden['made_from']}): "
                     + "; ".join(bad))
