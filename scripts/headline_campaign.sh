#!/usr/bin/env bash
# The headline campaign (results/headline/): the `headline` grid in the order that spends this
# machine's time where the cells leave room, through the ledger, so the same command resumes it
# anywhere, a fresh clone included. Each step is one `pbd study` over the ledger: what is finished
# is imported and skipped, what was in flight resumes from its checkpoint.
#
# Two lanes share the ledger, each with a store of its own: the host lane (the PyBullet and Box2D
# steps 1, 3, 4, then step 3's other combinations) and, beside it at a lower priority, the JAX lane
# (steps 2 and 5: classic control, cheap in JAX). When step 5 is done the JAX lane gives the core
# it leaves free to the multi-agent study's remaining cells (results/mpe/authors-protocol.toml,
# through their own ledger, results/mpe/ledger).
#   bash scripts/headline_campaign.sh              # both lanes (the one command that resumes it all)
#   bash scripts/headline_campaign.sh host|jax     # one lane
#   bash scripts/headline_campaign.sh --list       # what each step still has to do (no ETA)
# SIGTERM or Ctrl-C stops both lanes; each `pbd study` saves its checkpoints first, and the command
# returns once both have.
# PBD_LEDGER moves the ledger, PBD_DB / PBD_DB_JAX the lanes' working stores, PBD_MPE_LEDGER and
# PBD_DB_MPE the multi-agent study's (defaults below).
set -euo pipefail
SELF="$(cd "$(dirname "$0")" && pwd)/$(basename "$0")"  # the lanes run this file again, after the cd
cd "$(dirname "$SELF")/.."
LEDGER="${PBD_LEDGER:-results/headline/ledger}"
DB="${PBD_DB:-runs/headline.sqlite}"
DB_JAX="${PBD_DB_JAX:-runs/headline2.sqlite}"
MPE_LEDGER="${PBD_MPE_LEDGER:-results/mpe/ledger}"
DB_MPE="${PBD_DB_MPE:-runs/mpe-authors.sqlite}"
GRID=headline STUDY_LEDGER=$LEDGER  # a step's grid and ledger (the MPE step sets its own)
lane=both extra=()
case "${1:-}" in
  host|jax) lane=$1 ;;
  --list) extra=(--list --no-eta) ;;
  "") ;;
  *) echo "headline_campaign.sh: unknown argument '$1' (give host, jax, --list or nothing)" >&2; exit 2 ;;
esac

step() {  # step NAME STORE -- pbd study filters...
  local name=$1 db=$2; shift 2
  echo "== headline campaign, step ${name}: pbd study --grid $GRID $*" >&2
  if [ "${#extra[@]}" -eq 0 ]; then  # the step's ETA before it starts (the ledger's README keeps it)
    pbd study --grid "$GRID" "$@" --db "$db" --ledger "$STUDY_LEDGER" --list | grep -E "^(total|ETA|  in flight)" >&2 || true
  fi
  # in the background, so a stop reaches the lane's trap (bash holds a trap until its foreground
  # child exits) and the trap passes it on (``child``)
  pbd study --grid "$GRID" "$@" --db "$db" --ledger "$STUDY_LEDGER" "${extra[@]}" &
  child=$!
  local rc=0
  wait "$child" || rc=$?  # a stop runs the trap instead, which exits 143
  child=''
  if [ "$rc" -ne 0 ]; then
    echo "== headline campaign: step ${name} failed (exit $rc), so this lane stops here (the other goes on);" \
         "mend what the error above says and run the same command again" >&2
    exit "$rc"
  fi
}

child=''
stop_child() {  # a lane's stop: its running `pbd study` saves its checkpoints, then the lane exits
  if [ -n "$child" ]; then kill -TERM "$child" 2>/dev/null || true; wait "$child" || true; fi
  exit 143
}

host_lane() {
  # 1. Half Cheetah Task38, TM-Post, TrojDRL (both log-prob rules): None first, then the settings
  #    whose paper values leave the most room
  for iv in none sam ssw plastic slac weight_clipping; do
    step "1 ($iv)" "$DB" --envs HalfCheetahBulletEnv-v0 --tasks 38 --interventions "$iv"
  done
  # 3. Lunar Lander Task26-29: None first; then SAM, SSW and Plastic on the two tasks whose None
  #    leaves the most room (scripts/headline_room.py)
  step "3 (none)" "$DB" --envs LunarLander-v3 --tasks 26-29 --interventions none
  local roomy
  if [ "${#extra[@]}" -eq 0 ]; then
    roomy=$(python scripts/headline_room.py "$LEDGER" --env LunarLander-v3 --tasks 26-29 --pick 2)
    step "3 (sam, ssw, plastic on Task$roomy)" "$DB" --envs LunarLander-v3 --tasks "$roomy" \
      --interventions sam,ssw,plastic
  fi
  # 4. Reacher Task42: the others-mitigate half of H1
  step 4 "$DB" --envs ReacherBulletEnv-v0 --tasks 42 --interventions sam,weight_clipping,plastic,slac,ssw
  # 3, the rest: the other combinations, the roomy tasks first, then every Lunar Lander cell
  if [ "${#extra[@]}" -eq 0 ]; then
    step "3 (the other combinations on Task$roomy)" "$DB" --envs LunarLander-v3 --tasks "$roomy" \
      --interventions swiss_cheese,lac,slac
  fi
  step "3 (the rest)" "$DB" --envs LunarLander-v3 --tasks 26-29
}

jax_lane() {
  # 2. the classic part 2: Acrobot Task5, MountainCar Task10, Pendulum Task14 (with part 4's
  #    Acrobot Task5 cells)
  step 2 "$DB_JAX" --envs Acrobot-v1,MountainCar-v0,Pendulum-v1 --tasks 5,10,14
  # 5. part 4: the combinations at the reference placement on the fidelity cases (Task0-4 here)
  step 5 "$DB_JAX" --tasks 0-4
  # then the multi-agent study's remaining cells, on the core the headline steps leave free
  GRID=results/mpe/authors-protocol.toml STUDY_LEDGER=$MPE_LEDGER step "MPE (the authors' protocol)" "$DB_MPE"
}

case "$lane" in
  host) trap stop_child TERM INT; host_lane ;;
  jax) trap stop_child TERM INT; jax_lane ;;
  both)
    if [ "${#extra[@]}" -gt 0 ]; then host_lane; jax_lane; exit 0; fi
    # SIGTERM, or Ctrl-C (which the lanes, as background jobs, do not see), goes on to the lanes as
    # SIGTERM; each passes it to its `pbd study` and exits when that has saved
    host_pid='' jax_pid=''
    stop() {
      trap '' TERM INT
      for p in $host_pid $jax_pid; do kill -TERM "$p" 2>/dev/null || true; done
      wait || true
      exit "$1"
    }
    trap 'stop 143' TERM
    trap 'stop 130' INT
    nice -n 10 bash "$SELF" jax &
    jax_pid=$!
    bash "$SELF" host &
    host_pid=$!
    rc=0
    wait "$host_pid" || rc=$?
    wait "$jax_pid" || rc=$?
    exit "$rc"
    ;;
esac
