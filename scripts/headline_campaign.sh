#!/usr/bin/env bash
# The headline campaign (results/headline/): the `headline` grid in the order that spends this
# machine's time where the cells leave room, through the ledger, so the same command resumes it
# anywhere, a fresh clone included. Each step is one `pbd study` over the ledger: what is finished
# is imported and skipped, what was in flight resumes from its checkpoint.
#   bash scripts/headline_campaign.sh            # run (or resume) every step in order
#   bash scripts/headline_campaign.sh --list     # what each step still has to do (no ETA)
# PBD_LEDGER and PBD_DB move the ledger and the working store (defaults below).
set -euo pipefail
cd "$(dirname "$0")/.."
LEDGER="${PBD_LEDGER:-results/headline/ledger}"
DB="${PBD_DB:-runs/headline.sqlite}"
extra=("$@")
[ "${#extra[@]}" -gt 0 ] && [ "${extra[0]}" = "--list" ] && extra=(--list --no-eta)

step() {  # step NAME -- pbd study filters...
  local name=$1; shift
  echo "== headline campaign, step ${name}: pbd study --grid headline $*" >&2
  if [ "${#extra[@]}" -eq 0 ]; then  # the step's ETA before it starts (the ledger's README keeps it)
    pbd study --grid headline "$@" --db "$DB" --ledger "$LEDGER" --list | grep -E "^(total|ETA|  in flight)" >&2 || true
  fi
  pbd study --grid headline "$@" --db "$DB" --ledger "$LEDGER" "${extra[@]}"
}

# 1. Half Cheetah Task38, TM-Post, TrojDRL (both log-prob rules): None first, then the settings
#    whose paper values leave the most room
for iv in none sam ssw plastic slac weight_clipping; do
  step "1 ($iv)" --envs HalfCheetahBulletEnv-v0 --tasks 38 --interventions "$iv"
done
# 2. the classic part 2: Acrobot Task5, MountainCar Task10, Pendulum Task14
step 2 --envs Acrobot-v1,MountainCar-v0,Pendulum-v1 --tasks 5,10,14
# 3. Lunar Lander Task26-29: None first
step "3 (none)" --envs LunarLander-v3 --tasks 26-29 --interventions none
# 4. Reacher Task42: the others-mitigate half of H1
step 4 --envs ReacherBulletEnv-v0 --tasks 42 --interventions sam,weight_clipping,plastic,slac,ssw
