#!/usr/bin/env bash
# Publish the fidelity study into results/fidelity/: merge the stores of its second part (the
# headline grid), export one CSV of them and of the first part's published export (its store
# survives only as results/fidelity/runs.csv; the merged CSV keeps those runs), write the report
# (tables and claims over every run, figures from the stores' series), the claims table and the SCC
# diagnosis, regenerate FINDINGS.md's generated parts (the headline table and its prose, the robotic
# TM-Post table, the log-prob rule, the status table: scripts/findings_headline.py) and print the supporting figures
# the rest of FINDINGS.md cites (rewrite that rest from them by hand). Run from the repository root with the environment active; it trains nothing, and the
# stores may still be growing (it publishes what they hold now).
#
#   bash scripts/fidelity_publish.sh [results/headline/ledger runs/headline-a.sqlite ...]
#
# The sources are study stores or ledgers (`pbd merge` takes both); by default the headline
# campaign's ledger, which a fresh clone has, and any runs/headline*.sqlite beside it.
#
# FIDELITY_OUT=DIR writes into DIR instead of results/fidelity (the first part's export is read
# from DIR/runs.csv when it exists there, else from results/fidelity/runs.csv).
set -euo pipefail
out=${FIDELITY_OUT:-results/fidelity}
stores=("$@")
if [ ${#stores[@]} -eq 0 ]; then
  stores=(results/headline/ledger)
  for db in runs/headline*.sqlite; do [ -f "$db" ] && stores+=("$db"); done
fi
first=results/fidelity/runs.csv
[ -f "$out/runs.csv" ] && first=$out/runs.csv
mkdir -p "$out"
tmp=$(mktemp -d)
cp "$first" "$tmp/first.csv"
merged=$tmp/headline.sqlite
pbd merge "${stores[@]}" --into "$merged"
pbd study status --db "$merged" | head -1
pbd export --db "$merged" --csv "$tmp/first.csv" --out "$out/runs.csv"
[ -f "$out/released-code.csv" ] || cp results/fidelity/released-code.csv "$out/"  # claim 10 reads it
rm -rf "$out/report"
pbd report --db "$merged" --csv "$out/runs.csv" --out "$out/report"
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
if [ -f "$out/FINDINGS.md" ]; then
  python scripts/findings_headline.py --csv "$out/runs.csv" --findings "$out/FINDINGS.md" --write
fi
python scripts/fidelity_findings.py --csv "$out/runs.csv"
rm -rf "$tmp"
echo "published $n runs into $out (the claims: $out/claims.md; FINDINGS.md's generated parts rewritten);" \
     "now rewrite the rest of $out/FINDINGS.md from them"
