"""A study's progress line moves while a batch trains, by env steps, and never backwards."""

from __future__ import annotations

import io
import re

from plasticity_backdoor.study.execute import StudyProgress


def test_study_line_moves_within_a_batch_and_counts_runs_when_it_ends():
    out = io.StringIO()
    prog = StudyProgress(total=4, steps_total=4_000, out=out)
    report = prog.within(2_000)  # a batch of two runs, 1,000 steps each
    for done in range(1, 10):
        report(done, 10, 0.0)
    prog.advance(2, 2_000)
    lines = out.getvalue().splitlines()
    runs = [int(re.search(r"(\d+)/4 runs", x).group(1)) for x in lines]
    bars = [len(re.search(r"\[(#*) *\]", x).group(1)) for x in lines]
    assert len(lines) == 10  # 9 points inside the batch (5%, 10%, ... 45% of the study), then its end
    assert runs[:-1] == [0] * 9 and runs[-1] == 2
    assert bars == sorted(bars) and bars[-1] == 15  # half the steps: half the bar
    report2 = prog.within(2_000)
    report2(10, 10, 0.0)  # the end of a batch is counted by advance, not twice
    assert len(out.getvalue().splitlines()) == 10
