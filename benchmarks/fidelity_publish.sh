#!/usr/bin/env bash
# Publish the fidelity study's stores into results/fidelity/: merge the per-env stores, export the
# CSV, write the report, the claims table and the SCC diagnosis, and print the supporting figures
# FINDINGS.md cites (rewrite FINDINGS.md from them by hand). Run from the repository root with the
# environment active; it trains nothing, and the stores may still be growing (it publishes what
# they hold now).
#
#   bash benchmarks/fidelity_publish.sh [runs/fidelity-CartPole-v1.sqlite runs/fidelity-Acrobot-v1.sqlite]
#
# FIDELITY_OUT=DIR writes into DIR instead of results/fidelity (and merges into DIR/fidelity.sqlite).
set -euo pipefail
out=${FIDELITY_OUT:-results/fidelity}
stores=("$@")
[ ${#stores[@]} -gt 0 ] || stores=(runs/fidelity-CartPole-v1.sqlite runs/fidelity-Acrobot-v1.sqlite)
merged=runs/fidelity.sqlite
[ -z "${FIDELITY_OUT:-}" ] || { mkdir -p "$out"; merged=$out/fidelity.sqlite; }
rm -f "$merged" "$merged-wal" "$merged-shm"
pbd merge "${stores[@]}" --into "$merged"
pbd study status --db "$merged" | head -1
pbd export --db "$merged" --out "$out/runs.csv"
rm -rf "$out/report"
pbd report --db "$merged" --out "$out/report"
pbd claims --csv "$out/runs.csv" > "$out/claims.md"
n=$(($(wc -l < "$out/runs.csv") - 1))
{
  echo "# SCC diagnosis of the fidelity study ($n runs)"
  echo
  echo "Recompute: \`pbd diagnose --csv results/fidelity/runs.csv\` (paper placement) and" \
       "\`pbd diagnose --csv results/fidelity/runs.csv --placement reference\`."
  echo
  echo "## Paper placement"
  echo
  pbd diagnose --csv "$out/runs.csv"
  echo
  echo "## Reference placement (LN / SN where the released code puts them)"
  echo
  pbd diagnose --csv "$out/runs.csv" --placement reference
} > "$out/diagnosis.md"
python benchmarks/fidelity_findings.py --csv "$out/runs.csv"
echo "published $n runs into $out (the claims: $out/claims.md); now rewrite $out/FINDINGS.md from them"
