"""The paper's claims tested on a store's (or an export's) runs: one row per claim with the paper's
figure, ours with a 95% interval and n, and a verdict decided by a rule fixed in advance.

Two kinds of rule. The headline findings H1-H4, claim 9 and the log-prob rule rows are paired tests
over matched units with Holm's correction within each family, the room and BTP gates and their own
vocabulary (``hypotheses``, ``verdicts``, ``inference``; docs/verdicts.md; calibrated by
tests/unit/test_calibration.py). Claims 1-8 and 10 keep the bootstrap rules below. The first version
of these was fixed before any result came in; this one was revised after a review of the first table
(points that tested weaker or unlike statements), so it was written with that table in view. Each
revision is a rule change with a unit test on hand-made runs (tests/unit/test_claims.py):

- **one nearness rule** (``is_near``): the paper's value is *near* our CI when it lies inside it
  widened by ``NEAR`` at each end: 0.5 on the 1..8 rank scale, 0.05 for ASR/BTP, a factor of 2 for
  percentages and ratios. Effects, rankings, vectors and PDs all use it;
- **reproduced**: the direction holds (where the claim has one) and the paper's value is near our
  CI. An effect's direction holds when its 95% CI is clear of "no effect" (0 for differences, 1
  for ratios) on the paper's side; a claim without a paper figure needs only that;
- **direction only**: the direction holds, the paper's value is not near our CI;
- **not reproduced**: our CI is clear of "no effect" on the other side (or, for a claim without a
  direction, a vector or PD value, the paper's value is not near our CI);
- **firm null**: the CI covers "no effect" and the paper's effect is not near it: the runs rule out
  an effect of the paper's size (only where the paper gives one);
- **inconclusive**: the CI covers "no effect" and the paper's effect; "inconclusive (needs …)" says
  which runs are missing where a row cannot be computed.

Runs whose training went non-finite (``diverged_at``; older exports: no BTP) measure nothing: no
row reads them, and a last row lists them.

CIs resample cases (env x task x attack x threat x seed x log-prob rule) with replacement, 2,000
times, a fixed seed. Once a row's cases span ``MIN_TASKS`` (5) tasks or more, a task-cluster CI
(tasks drawn with replacement, each with all of its cases) stands beside the case CI, and the
verdict reads the hull of the two (the wider end of each): a task's seeds and settings share its
difficulty, so its cases are not independent draws, while a bootstrap over five or six tasks can
come out narrower than the case bootstrap (on the first fidelity export it did, where three of
six tasks sit at ASR 1.0). The note says which CI the verdict used. Like for like (every claim,
headline rows too): our runs enter a comparison with a paper cell only for the attacks (and
categories) the cell covers, and a "paper" figure built from the paper's cells averages them over
the (attack, category) cells our units cover, weighted by our units.

The claims:

1. only v31 < v11: Weight Clipping ranks below None on weight magnitude (CI of v11 - v31 > 0) and
   no other intervention does (no CI of v11 - v_p1 lies above 0); paper v31 = 1.28 near our CI.
2. Spectral Norm ranks best on effective rank: the runner-up's mean rank minus SN's has a CI above
   0; 2b. WD and LN rank below None on effective rank (v52 < v12, v62 < v12: both CIs of the
   difference above 0; paper 3.15, 3.23). 3. SAM ranks lowest on sharpness (runner-up rule; signed,
   as the paper ranks it, and on |λ|). 4. v(S&P), v(WD), v(LN): every component near. 5. PD:
   *order* reproduced when >= 95% of replicates keep Swiss Cheese < Plastic < SLac < SSW; *values*
   reproduced when every paper PD lies in its CI widened by 0.5 per pairwise distance in the sum
   (1 pair for Swiss Cheese, 3 for the others). Rows "ref" swap LN / SN for their
   reference-placement runs.
6. None's monitored range (max - min over training) grows under attack: per env, TM-Scratch None
   runs of the attacks run on all of the env's tasks against the same env's conventional (attack
   "none") runs (the paper's figure), as a ratio of mean ranges; the pooled figure (every env,
   threat and attack) is a row marked "pooled (not the verdict)".
7. SAM's final |sharpness| relative to None's in the same case: geometric mean over cases (a
   bootstrap of the mean log ratio), the median beside it.
8. classic-control cells: the paper's mean inside our mean ± std (counted; no verdict).
9. TM-Post moves ASR / BTP more than TM-Scratch (H2 with the log-prob rules pooled, matched within
   a rule), and TM-Post Weight Clipping / Spectral Norm lower ASR (BTP) against None on the TrojDRL
   classic-control runs, as the paper's cells: one family of ``hypotheses``' paired tests.
10. the released code's own runs (maoubo/Plasticity; not figures of the paper), read from
   ``released-code.csv`` beside the export, beside ours under its log-prob rule: reproduced when
   within max(0.05, our std) of their run.

Headline findings, each under each log-prob rule apart ("released": the sampled action's log-prob,
the released code's; "recomputed": a†'s own); an attack the rule cannot change (SleeperNets) counts
under both, an export without the column is "released". Rows are labelled "H1 post/released",
"H2 post-scratch/recomputed", ...; a rule whose rule-dependent attacks have no runs stands on the
others, and its notes name the missing ones. The rules are ``hypotheses``' (H1 per intervention and
category against None, with a summary; H2 post minus scratch; H3 against None and over every
member, an intersection-union test; H4 Spearman's rho with its exact p), rendered here with the raw
and Holm p, the interval (a bootstrap only where the differences take enough distinct values, else
the permutation interval), the room and BTP gates in the note. Rows "rule" give, for each TM-Post
cell run under both log-prob rules, recomputed minus released ASR with its p.

The package, each module importing only those above it:

- ``rules``: the constants (``NEAR``, the resampling's size and seed, the settings, the paper's PDs)
  and the verdict rules (``is_near``, ``decide``, ``verdict``);
- ``row``: ``Claim``, one row of the table, and its ``COLUMNS``;
- ``resampling``: the case and task-cluster bootstrap and how its CIs are written;
- ``inputs``: runs read and typed, the runs no claim reads, matched units, the released code's runs;
- ``rankings``: claims 1-5; ``monitored``: claims 6 and 7; ``cells``: claims 8 and 10;
- ``paired``: a ``hypotheses`` row said as a claim; ``findings``: H1-H4, claim 9 and the rule rows;
- ``table``: ``all_claims``, every family in order, and ``table_markdown``.
"""

from plasticity_backdoor.analysis.claims.cells import cell_claim, reference_claim
from plasticity_backdoor.analysis.claims.findings import (
    Found,
    h1_claims,
    h2_claims,
    h3_claims,
    h4_claims,
    headline,
    rule_claims,
    threat_claim,
)
from plasticity_backdoor.analysis.claims.inputs import (
    RELEASED_FILE,
    asr_missing,
    diverged,
    read_csv,
    read_released,
    released_beside,
    rules_of,
    runs_from_rows,
)
from plasticity_backdoor.analysis.claims.monitored import monitored_range, range_claims, sam_claim
from plasticity_backdoor.analysis.claims.rankings import ranking_claims
from plasticity_backdoor.analysis.claims.row import COLUMNS, Claim
from plasticity_backdoor.analysis.claims.rules import (
    ATTACK_LABELS,
    CATEGORIES,
    H3_COMBINATIONS,
    MIN_TASKS,
    NEAR,
    PAPER_PD,
    REPS,
    RULES,
    SEED,
    SETTINGS,
    SWAP_REFERENCE,
    THREATS,
    decide,
    is_near,
    verdict,
)
from plasticity_backdoor.analysis.claims.table import all_claims, table_markdown

__all__ = [  # in the order the single module defined them (the API page follows it)
    "REPS", "SEED", "NEAR", "MIN_TASKS", "SETTINGS", "SWAP_REFERENCE", "RULES", "THREATS", "CATEGORIES",
    "ATTACK_LABELS", "H3_COMBINATIONS", "PAPER_PD", "Claim", "COLUMNS", "is_near", "decide", "verdict",
    "runs_from_rows", "rules_of", "ranking_claims", "monitored_range", "range_claims", "sam_claim", "cell_claim",
    "RELEASED_FILE", "read_released", "released_beside", "reference_claim", "Found", "h1_claims", "h2_claims",
    "h3_claims", "h4_claims", "threat_claim", "rule_claims", "headline", "all_claims", "diverged", "asr_missing",
    "read_csv", "table_markdown",
]
