"""A study's progress line moves while a batch trains, by env steps, and never backwards; its ETA
adds what each batch costs (training at the measured speed, a compile, an evaluation)."""

from __future__ import annotations

import io
import re

from plasticity_backdoor.study.execute import StudyProgress


def test_study_line_moves_within_a_batch_and_counts_runs_when_it_ends():
    out = io.StringIO()
    prog = StudyProgress(total=4, steps_total=4_000, out=out)
    report = prog.within(2_000)  # a batch of two runs, 1,000 steps each
    for done in range(0, 10):  # the first call says where training starts (0: fresh)
        report(done, 10, 0.0)
    prog.advance(2, 2_000)
    lines = out.getvalue().splitlines()
    runs = [int(re.search(r"(\d+)/4 runs", x).group(1)) for x in lines]
    bars = [len(re.search(r"\[(#*) *\]", x).group(1)) for x in lines]
    assert len(lines) == 11  # the start, 9 points inside the batch (5%, 10%, ... 45% of the study), then its end
    assert runs[:-1] == [0] * 10 and runs[-1] == 2
    assert bars == sorted(bars) and bars[-1] == 15  # half the steps: half the bar
    report2 = prog.within(2_000)
    report2(10, 10, 0.0)  # the end of a batch is counted by advance, not twice
    assert len(out.getvalue().splitlines()) == 11


def test_a_resumed_batch_counts_only_this_process_s_work():
    """A batch resumed at 60% of its updates: those steps are an earlier process's, so they leave the
    line's total and its rate, and the ETA is the time the remaining 40% takes."""
    from plasticity_backdoor.study.execute import ProviderProgress

    out = io.StringIO()
    prog = StudyProgress(total=2, steps_total=2_000, out=out)
    report = prog.within(2_000)
    report(6, 10, 100.0)
    assert prog.steps_total == 800
    report(8, 10, 110.0)
    assert re.search(r"0/2 runs", out.getvalue())
    # no run has finished, but training is under way: an ETA from its rate, not "warming up"
    last = out.getvalue().splitlines()[-1]
    assert "warming up" not in last and re.search(r"eta [\d,]+s \(the first batch's training rate\)", last)
    prov = ProviderProgress(total=3, steps_total=3_000, out=out)

    class Cfg:
        env_steps = 1_000
        env = type("E", (), {"id": "X"})
        intervention = type("I", (), {"label": "none"})

    stage = prov.stage(Cfg, 3)
    stage(5, 10, 50.0)  # resumed at half: 1,500 of the 3,000 steps are not this process's
    assert (prov.steps, prov.steps_total) == (0, 1_500)
    stage(10, 10, 60.0)
    assert prov.steps == 1_500 and prov.done == 3
    assert "eta 0s" in out.getvalue().splitlines()[-1]


def test_the_eta_charges_the_monitor_at_the_real_runs_count_of_samples(monkeypatch):
    """A 20-update calibration measures every update; the real run measures ~100 of its updates.
    The update and the sample are timed apart and each charged at the real run's count."""
    from types import SimpleNamespace

    from plasticity_backdoor import registry
    from plasticity_backdoor.config import AttackConfig, CaseConfig
    from plasticity_backdoor.metrics.monitor import MonitorConfig, schedule
    from plasticity_backdoor.study import loop

    def fake_train(cfg, seeds, monitor=None, **_):
        # 0.05 s an update, 0.2 s more a monitored update, 3 s of compile
        return SimpleNamespace(train_s=cfg.num_updates * (0.05 + (0.2 if monitor is not None else 0.0)), compile_s=3.0)

    calls = []
    monkeypatch.setattr(loop, "train", fake_train)
    monkeypatch.setattr(loop, "evaluate", lambda cfg, tr, seeds, mirror: calls.append(1) or ([], 1.5))
    env = registry.env_spec("CartPole-v1")
    cfg = CaseConfig(env=env, task=registry.task(0), attack=AttackConfig(name="trojdrl"), total_timesteps=1_000_000)
    r = loop.calibrate(cfg, 4, MonitorConfig())
    seconds = cfg.num_updates * 0.05 + len(schedule(cfg.num_updates)[0]) * 0.2
    assert abs(r["steps_per_s"] - 4 * cfg.env_steps / seconds) < 1e-6 * r["steps_per_s"]
    assert (r["compile_s"], r["eval_s"], len(calls)) == (3.0, 1.5, 2)  # the evaluation timed once compiled
    plain = loop.calibrate(cfg, 4, None)
    assert abs(plain["steps_per_s"] - 4 * cfg.env_steps / (cfg.num_updates * 0.05)) < 1e-6 * plain["steps_per_s"]


def test_the_eta_adds_each_batchs_steps_compile_and_evaluation(monkeypatch):
    from plasticity_backdoor import registry
    from plasticity_backdoor.config import AttackConfig, CaseConfig
    from plasticity_backdoor.study import execute

    monkeypatch.setattr(execute, "calibrate", lambda cfg, width, monitor: {"steps_per_s": 1000.0, "compile_s": 10.0,
                                                                           "eval_s": 4.0})
    env = registry.env_spec("CartPole-v1")
    cfg = CaseConfig(env=env, task=registry.task(0), attack=AttackConfig(name="trojdrl"), total_timesteps=10_240)
    batches = [[(cfg, 0), (cfg, 1)], [(cfg, 2), (cfg, 3)], [(cfg, 4)]]  # most common width: 2
    est = execute.estimate(batches, [], None)
    steps = cfg.env_steps
    assert est["rates"]["CartPole-v1"]["lanes"] == 2
    assert abs(est["eta_s"] - (5 * steps / 1000.0 + 3 * 10.0 + 4.0 * (2 + 2 + 1) / 2)) < 1e-9
