"""The calibration and power of the headline rules on datasets shaped like an export's runs (what
tests/unit/test_calibration.py asserts, as tables):

    python scripts/verdict_calibration.py --csv results/fidelity/runs.csv [--datasets 1000]

First, per family, the share of null datasets in which any row reads significant, beside the bound
the test accepts; then, per row, the paper's ASR change planted with room everywhere: its mean and
spread over the datasets, whether it is resolvable, and how often each word comes out.
"""

from __future__ import annotations

import argparse

from plasticity_backdoor.analysis import calibration as ca
from plasticity_backdoor.analysis.claims import diverged, read_csv
from plasticity_backdoor.analysis.report import paper_tables, setting_label


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--csv", default="results/fidelity/runs.csv")
    ap.add_argument("--datasets", type=int, default=ca.DATASETS, help="null datasets (power: --power-datasets)")
    ap.add_argument("--power-datasets", type=int, default=ca.POWER_DATASETS)
    args = ap.parse_args()
    runs = [r for r in read_csv(args.csv) if not diverged(r) and r.get("algo") in (None, "", "ppo")]
    paper = paper_tables()
    rates = ca.false_rates(runs, paper, setting_label, args.datasets)
    print(f"| family | false positives in {args.datasets} null datasets | accepted up to |\n|---|---|---|")
    for family, rate in rates.items():
        print(f"| {family} | {rate:.3f} | {ca.allowed(args.datasets):.3f} |")
    rows = ca.power(runs, paper, setting_label, args.power_datasets)
    print(f"\n| family | row | planted ΔASR (mean ± sd over {args.power_datasets}) | resolvable | found | firm null |"
          " words |\n|---|---|---|---|---|---|---|")
    for r in rows:
        words = ", ".join(f"{w} {v:.2f}" for w, v in r["words"].items() if v)
        print(f"| {r['family']} | {' '.join(str(x) for x in r['row'])} | {r['planted']:+.3f} ± {r['sd']:.3f} | "
              f"{'yes' if r['resolvable'] else 'no'} | {r['found']:.2f} | {r['firm_null']:.2f} | {words} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
