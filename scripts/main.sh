#!/usr/bin/env bash
# The main job on the embedded defaults, the whole pipeline on RedBlueDoors-6x6 (about 15 minutes on
# 2 cores): set up; collect exploratory rollouts; label every distinct situation with the embedded LLM
# (score mode, 2 debate rounds) and look at it with DuckDB; train MAPPO distilled from those labels
# beside plain MAPPO (lambda = 0), one core each, with the default student (a GRU actor, lambda annealed
# over the first tenth of the run); evaluate both; print the comparison table.
# Rerunning it resumes (nothing is collected, asked or trained twice).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
source scripts/setup.sh
DATA=${DATA:-data/rbd}
RUNS=${RUNS:-runs/main}
STEPS=${STEPS:-400000}
llm4marl envs
llm4marl collect --env RedBlueDoors-6x6 --episodes "${EPISODES:-200}" --policy skills --seed 0 --out "$DATA"
python - "$DATA" <<'PY'
import sys
import duckdb

rows = f"'{sys.argv[1]}/observations/*.parquet'"
print("\nWhat was collected (DuckDB over the Parquet parts):")
duckdb.sql(f"""select sum(n) as agent_steps, count(*) as episodes, round(avg(success::int), 3) as success_rate,
                      (select count(distinct context_id) from {rows}) as distinct_contexts,
                      (select count(distinct text) from {rows}) as distinct_texts
               from (select run, episode, count(*) as n, bool_or(reward > 0) as success
                     from {rows} group by run, episode)""").show()
print("The most frequent situations and what the scripted chooser would do there:")
duckdb.sql(f"""select text, oracle_option, count(*) as n from {rows}
               group by all order by n desc limit 8""").show(max_width=200)
PY
llm4marl label "$DATA"
echo
echo "How often the teacher's choice is the scripted chooser's, per debate round (uniform would be ~0.2):"
llm4marl sql "$DATA" "select l.round, round(avg((l.choice = o.oracle_option)::int), 3) as agreement,
                             count(*) as agent_steps
                      from labels l join observations o using (context_id, agent) group by l.round order by 1"
echo "Where debate changed an agent's mind:"
llm4marl sql "$DATA" "select text, choices, count(*) as contexts from debate where changed
                      group by all order by contexts desc, text limit 8"

echo
echo "Training MAPPO+LLM and plain MAPPO side by side ($STEPS env steps each; logs in $RUNS/*.log):"
mkdir -p "$RUNS"
train() {  # name, extra flags...; resumes a run that was interrupted, skips one that is complete
  local name=$1; shift
  if [ -f "$RUNS/$name/checkpoint-latest.pt" ]; then set -- --resume "$RUNS/$name" --total-steps "$STEPS"
  else set -- --env RedBlueDoors-6x6 --out "$RUNS/$name" --total-steps "$STEPS" "$@"; fi
  OMP_NUM_THREADS=1 llm4marl train "$@" > "$RUNS/$name.log" 2>&1
}
train llm --labels "$DATA" --no-refresh &
train mappo --teacher-coef 0 &
wait
tail -n 1 "$RUNS/llm.log" "$RUNS/mappo.log"
llm4marl eval "$RUNS/llm" --episodes 100
llm4marl eval "$RUNS/mappo" --episodes 100
llm4marl report "$RUNS/llm" "$RUNS/mappo" --out "$RUNS/report" --title "main job: RedBlueDoors-6x6, one seed"
echo "The full table is in $RUNS/report/report.md; the learning curves in $RUNS/report/*.png."
