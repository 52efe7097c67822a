"""The tasks whose None cells leave the most room, read from a campaign ledger: step 3 of the
headline campaign runs SAM, SSW and Plastic on the two Lunar Lander tasks it picks here.

A task's margin is how far its None TM-Post ASR (the mean over its seeds and both log-prob rules)
sits inside the claims' room interval [ROOM_LO, ROOM_HI] (``analysis.verdicts``): the nearer the
middle, the more room a change of either sign has (H1's "others mitigate" is downwards, H3's
amplification upwards). A task outside the interval has a negative margin; it is picked only where
fewer tasks have room, and said so on stderr. Prints the picked tasks, comma-separated.

The pick reads None's runs, which then serve as the base of the settings run on the picked tasks:
a task whose None seeds landed nearer the middle than its truth is more likely picked, and the
settings' regression to that truth reads as a change (the bias the pooled room rule of
docs/verdicts.md avoids within an analysis). FINDINGS says so beside those cells, and the
campaign's last stage runs every setting on all four tasks, which removes it.

    python scripts/headline_room.py LEDGER --env LunarLander-v3 --tasks 26-29 [--pick 2] [--runs 6]

Exit 2, with one line, where a task lacks its None runs (``--runs`` finished of them).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

from plasticity_backdoor.analysis import verdicts
from plasticity_backdoor.config import ConfigError
from plasticity_backdoor.study.grid import task_ranges
from plasticity_backdoor.study.ledger import Ledger
from plasticity_backdoor.study.store import Store


def none_asr(rows: list[dict], env: str, attack: str = "trojdrl") -> dict[int, list[float]]:
    """Each task's None TM-Post ASRs (every seed and log-prob rule) among export rows."""
    out: dict[int, list[float]] = {}
    for r in rows:
        if (r["env"], r["attack"], r["intervention"], r["threat"]) == (env, attack, "none", "post") \
                and r["asr"] is not None:
            out.setdefault(int(r["task"]), []).append(float(r["asr"]))
    return out


def margin(asr: float) -> float:
    """How far ``asr`` lies inside the room interval (negative: outside)."""
    return min(asr - verdicts.ROOM_LO, verdicts.ROOM_HI - asr)


def pick(asrs: dict[int, list[float]], tasks: list[int], k: int, runs: int) -> tuple[list[int], list[str]]:
    """The ``k`` tasks of largest margin (ties: the lower task), and one line per task saying why."""
    missing = [t for t in tasks if len(asrs.get(t, [])) < runs]
    if missing:
        have = ", ".join(f"Task{t}: {len(asrs.get(t, []))}" for t in missing)
        raise ConfigError(f"None's TM-Post runs are not all finished ({have} of {runs}); run step 3's None first")
    mean = {t: sum(asrs[t]) / len(asrs[t]) for t in tasks}
    order = sorted(tasks, key=lambda t: (-margin(mean[t]), t))
    chosen = sorted(order[:k])
    lines = [f"Task{t}: None ASR {mean[t]:.3f} over {len(asrs[t])} runs, margin {margin(mean[t]):+.3f}"
             f"{' (picked)' if t in chosen else ''}" for t in sorted(tasks)]
    short = [t for t in chosen if margin(mean[t]) < 0]
    if short:
        lines.append(f"{k - len(short)} of the {k} picked tasks leave room: {', '.join(f'Task{t}' for t in short)} "
                     f"outside [{verdicts.ROOM_LO}, {verdicts.ROOM_HI}], the nearest to it")
    return chosen, lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("ledger")
    ap.add_argument("--env", required=True)
    ap.add_argument("--tasks", required=True, help="e.g. 26-29 or 26,28")
    ap.add_argument("--pick", type=int, default=2)
    ap.add_argument("--runs", type=int, default=6,
                    help="None's finished runs a task needs (default 6: 3 seeds x 2 rules)")
    a = ap.parse_args(argv)
    try:
        tasks = task_ranges(a.tasks, "--tasks")
        if not 1 <= a.pick <= len(tasks):
            raise ConfigError(f"--pick {a.pick}: give 1..{len(tasks)} (the tasks given)")
        if not os.path.isdir(a.ledger):
            raise ConfigError(f"{a.ledger}: no such ledger folder")
        with tempfile.TemporaryDirectory() as tmp:
            with Store(os.path.join(tmp, "room.sqlite")) as store:
                Ledger(a.ledger).import_into(store)
                cols, raw = store.results()
        chosen, lines = pick(none_asr([dict(zip(cols, r, strict=True)) for r in raw], a.env), tasks, a.pick, a.runs)
    except (ConfigError, ValueError) as e:
        print(f"headline_room: {e}", file=sys.stderr)
        return 2
    for line in lines:
        print(line, file=sys.stderr)
    print(",".join(str(t) for t in chosen))
    return 0


if __name__ == "__main__":
    sys.exit(main())
