"""The screen's log-prob table: per task, the TM-Post providers' probability of a+ at the trigger,
the stale log-ratio the released rule leaves on a tampered transition, and TM-Post TrojDRL's ASR
under each log-prob rule (means over seeds; diverged runs left out), from a study export: the
screen's, or any other's (``--intervention`` picks the setting; None by default).

    python scripts/screen_logp.py --csv results/screen/runs.csv
    python scripts/screen_logp.py --csv results/fidelity/runs.csv --intervention sam
"""

from __future__ import annotations

import argparse
import math
from collections import defaultdict

from plasticity_backdoor.study.store import read_export


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--csv", required=True)
    ap.add_argument("--intervention", default="none", help="the setting's label as the export writes it")
    args = ap.parse_args()
    cols, rows = read_export(args.csv)
    ix = {c: i for i, c in enumerate(cols)}
    get = lambda r, c: r[ix[c]] if c in ix else None  # older exports lack the newer columns
    cells: dict[tuple[int, str], dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        if (get(r, "threat") != "post" or get(r, "attack") != "trojdrl" or get(r, "diverged_at") is not None
                or get(r, "intervention") != args.intervention):
            continue
        c = cells[(get(r, "task"), get(r, "env"))]
        c[f"asr_{get(r, 'logp_rule')}"].append(get(r, "asr"))
        for k in ("release_target_prob", "release_stale_logratio"):
            v = get(r, k)
            if v is not None and not (isinstance(v, float) and math.isnan(v)):
                c[k].append(v)
    mean = lambda v, f="{:.3f}": f.format(sum(v) / len(v)) if v else "—"
    print("| task | env | providers' π(a†) at the trigger | stale log-ratio (mean) | "
          "TM-Post TrojDRL ASR, released / recomputed |")
    print("|---|---|---|---|---|")
    for (task, env), c in sorted(cells.items()):
        ratio = mean(c["release_stale_logratio"], "{:.2f}")
        print(f"| Task{task} | {env} | {mean(c['release_target_prob'])} | {ratio} | "
              f"{mean(c['asr_released'])} / {mean(c['asr_recomputed'])} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
