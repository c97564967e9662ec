"""Benchmark: how far apart two labellings of the same situations by the same teacher are.

Score mode is deterministic on one llama.cpp build and CPU (any thread count); across CPU families the
kernels round differently, so the option probabilities move in the last digits and a near tie can flip.
This compares the (context, agent, round) labels two datasets share for one teacher id: the mean and
largest |delta P| over their options, and how many choices (argmax) differ. Each labels part names the
build that scored it (the dataset card lists them), so the figure can be set beside what differed.

    # the same 20 situations labelled twice here, one thread and two, against the committed labels
    llm4marl collect --env RedBlueDoors-6x6 --episodes 200 --policy skills --seed 0 --out /tmp/d/t1
    cp -r /tmp/d/t1 /tmp/d/t2
    llm4marl label /tmp/d/t1 --limit 20 --threads 1
    llm4marl label /tmp/d/t2 --limit 20 --threads 2
    python benchmarks/label_drift.py /tmp/d/t1 /tmp/d/t2 docs/results/datasets/marl/RedBlueDoors-6x6
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import duckdb

from llm4marl.datasets.card import builds
from llm4marl.datasets.store import Dataset
from llm4marl.pipeline.label import resolve_teacher_id


def _rows(data: Dataset, teacher_id: str) -> str:
    return (f"(select context_id, agent, round, choice, unnest(options) as o, unnest(probs) as p "
            f"from read_parquet({data.sql_glob('labels')}) where teacher_id = '{teacher_id}')")


def drift(a: Dataset, b: Dataset, teacher_id: str) -> dict[str, float]:
    """Over the (context, agent, round) labels of ``teacher_id`` both datasets hold: how many, the mean
    and largest |delta P| of an option, and how many choices differ."""
    (n, flips), = duckdb.sql(f"""
        select count(*), coalesce(sum((x.choice <> y.choice)::int), 0) from
          (select distinct context_id, agent, round, choice from {_rows(a, teacher_id)}) x
          join (select distinct context_id, agent, round, choice from {_rows(b, teacher_id)}) y
          using (context_id, agent, round)""").fetchall()
    (mean, top), = duckdb.sql(f"""
        select coalesce(avg(abs(x.p - y.p)), 0), coalesce(max(abs(x.p - y.p)), 0)
        from {_rows(a, teacher_id)} x join {_rows(b, teacher_id)} y using (context_id, agent, round, o)""").fetchall()
    return {"labels": int(n), "choices_differ": int(flips), "mean_abs_dp": float(mean), "max_abs_dp": float(top)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data", nargs="+", type=Path, help="two or more labelled datasets of the same env")
    parser.add_argument("--teacher-id", help="the teacher to compare (default: the first dataset's only one)")
    args = parser.parse_args()
    if len(args.data) < 2:
        parser.error("give two or more datasets")
    sets = [Dataset.open(p) for p in args.data]
    tid = resolve_teacher_id(sets[0], args.teacher_id)
    for d in sets:
        print(f"{d.root}: " + "; ".join(f"{n} contexts by {b}" for b, n in sorted(builds(d.manifest, tid).items())))
    print(f"\nteacher {tid}: (context, agent, round) labels in both, choices that differ, mean / max |delta P|")
    for x, y in itertools.combinations(sets, 2):
        r = drift(x, y, tid)
        print(f"{x.root} vs {y.root}: {r['labels']} labels, {r['choices_differ']} choices differ, "
              f"|dP| mean {r['mean_abs_dp']:.4f}, max {r['max_abs_dp']:.4f}")


if __name__ == "__main__":
    main()
