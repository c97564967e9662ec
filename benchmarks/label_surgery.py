"""Diagnosis, not a teacher: what does one kind of teacher error cost the student?

Copies a labelled dataset and removes one option's probability from its stored distributions (every
teacher's, every round) wherever the agent's text lacks a phrase, renormalising the rest; prints the agreement with
the local chooser before and after and how much mass was moved. Train on the copy as on any labelled
dataset (``llm4marl train --labels COPY --no-refresh``) and compare with the labels as they were.

    python benchmarks/label_surgery.py docs/results/datasets/marl/RedBlueDoors-6x6 runs/rbd-no-early-blue \\
        --option "open blue door" --unless "open red door"

That one is the LLM's error that ends a RedBlueDoors episode: opening the blue door while the agent
has not seen the red door open (the text names an open red door once the agent has seen it).
``--option`` may be a shell-style pattern (``fnmatch``): every option it matches is removed, e.g. the
LLM's one error on LavaDoorKey, a key-holder told to drop its key before it has seen a door:

    python benchmarks/label_surgery.py runs/t1/data/LavaDoorKey runs/lava-no-early-drop \\
        --option "drop * key" --unless "door"
"""

from __future__ import annotations

import argparse
import fnmatch
import shutil
from pathlib import Path

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq

from llm4marl.datasets.files import atomic_write_parquet
from llm4marl.datasets.store import Dataset
from llm4marl.errors import UserError
from llm4marl.pipeline.label import LABELS, teacher_distributions
from llm4marl.pipeline.quality import local_targets, step_agreement


def operate(src: Path, dst: Path, option: str, unless: str) -> tuple[int, int]:
    """The copy at ``dst`` with ``option`` (every option it matches, a pattern) removed where the text
    lacks ``unless``: (rows changed, rows)."""
    if dst.exists():
        raise UserError(f"{dst} exists; give a new folder (the copy is made from {src}).")
    shutil.copytree(src, dst)
    ds = Dataset.open(dst)
    texts = dict(((cid, a), text) for cid, a, text in duckdb.sql(
        f"select context_id, agent, any_value(text) from read_parquet({ds.sql_glob('observations')}) "
        "group by context_id, agent").fetchall())
    changed = total = 0
    for part in ds.part_paths(LABELS):
        table = pq.read_table(part)
        rows = table.to_pylist()
        for row in rows:
            total += 1
            text = texts.get((row["context_id"], row["agent"]))
            hit = [i for i, o in enumerate(row["options"]) if fnmatch.fnmatchcase(o, option)]
            if text is None or unless in text or not hit:
                continue
            probs = list(row["probs"])
            for i in hit:
                probs[i] = 0.0
            if sum(probs) <= 0:
                continue  # the option was all the teacher said: left as it is
            row["probs"] = [p / sum(probs) for p in probs]
            changed += 1
        atomic_write_parquet(part, pa.Table.from_pylist(rows, schema=table.schema))
    return changed, total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("src", type=Path)
    parser.add_argument("dst", type=Path)
    parser.add_argument("--option", required=True, help="the option whose probability is removed (a pattern: fnmatch)")
    parser.add_argument("--unless", required=True, help="... except where the agent's text holds this phrase")
    args = parser.parse_args()
    changed, total = operate(args.src, args.dst, args.option, args.unless)
    print(f"{changed} of {total} stored distributions changed")
    for path in (args.src, args.dst):
        ds = Dataset.open(path)
        local = local_targets(ds)
        for teacher_id in ds.manifest["teachers"]:  # every teacher of the dataset: each was operated on
            for how in ("first", "last"):
                a = step_agreement(teacher_distributions(ds, teacher_id, how), ds, local)
                print(f"{path!s:<50} {teacher_id} {how:<6} against the local chooser, per agent-step: "
                      f"top-1 {a.top1:.3f}, mean P {a.mean_p:.3f}")


if __name__ == "__main__":
    main()
