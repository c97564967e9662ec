"""Diagnosis: how often do the two agents of a situation get the same option, from the LLM (each
debate round) and from the scripted chooser? Debate that copies would raise it above round 1.

    python benchmarks/joint_choices.py docs/results/datasets/marl/*

Per labelled situation with two agents (the first two, where there are more): "same option" is the
same option text, "same object" the same key / door / ball / box under any verb (explore and wait
have none). The chooser can pick differently for situations that read alike (it sees the state,
not the text), so its figure is a mean over each situation's observed pairs first.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import duckdb

OBJECT = "regexp_replace({c}, '^(go to|pick up|open|drop) ', '')"


def same(c_a: str, c_b: str) -> str:
    return (f"{c_a} = {c_b} AS same_option, {OBJECT.format(c=c_a)} = {OBJECT.format(c=c_b)} "
            f"AND {c_a} NOT IN ('explore', 'wait') AS same_object")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("datasets", type=Path, nargs="+", help="labelled dataset folders (one env each)")
    args = parser.parse_args()
    for d in args.datasets:
        labels, obs = f"read_parquet('{d}/labels/**/*.parquet')", f"read_parquet('{d}/observations/**/*.parquet')"
        rows = duckdb.sql(f"""
            WITH l AS (SELECT context_id, agent, round, choice FROM {labels} WHERE valid AND agent < 2),
            o AS (SELECT DISTINCT context_id, agent, oracle_option FROM {obs} WHERE agent < 2),
            llm AS (SELECT a.round, {same('a.choice', 'b.choice')} FROM l a JOIN l b
                    ON a.context_id = b.context_id AND a.round = b.round AND a.agent < b.agent),
            chooser AS (SELECT a.context_id, {same('a.oracle_option', 'b.oracle_option')} FROM o a JOIN o b
                        ON a.context_id = b.context_id AND a.agent < b.agent
                        WHERE a.context_id IN (SELECT context_id FROM l)),
            per_context AS (SELECT avg(same_option::INT) AS so, avg(same_object::INT) AS sb FROM chooser
                            GROUP BY context_id)
            SELECT 'LLM, round ' || round::VARCHAR, count(*), avg(same_option::INT), avg(same_object::INT)
            FROM llm GROUP BY round
            UNION ALL SELECT 'chooser', count(*), avg(so), avg(sb) FROM per_context
            ORDER BY 1 DESC""").fetchall()
        print(d)
        for who, n, option, obj in rows:
            print(f"  {who:<13} {n:4d} situations   same option {option:.3f}   same object {obj:.3f}")


if __name__ == "__main__":
    main()
