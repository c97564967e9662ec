"""Diagnosis: what can be made of a label run's stored distributions without asking the model again?

Two transforms of the round-1 distributions, measured per agent-step against the scripted chooser
(``llm4marl.pipeline.quality.step_agreement``) beside round 1 and the stored debate rounds:

- **exclusive errands**, a rule in place of debate: the agents of a situation, most confident
  first, keep their favourite option unless a more confident agent already took the same errand
  (an option on an object; explore and wait are never taken), in which case that option's mass is
  removed and the rest renormalised (repeated until a free one is on top). It is what a debate
  that stops two agents doing the same job could do at best with the model's own second choices.
- **sharpening**: p_i^t / sum_j p_j^t (t > 1 sharper, t < 1 flatter). Top-1 is unchanged; the mean
  probability of the chooser's option and the log-likelihood (a proper score) are what move. The
  first rises with any t > 1 wherever top-1 beats the mean P, so it is read beside the second.

    python benchmarks/label_transforms.py docs/results/datasets/marl/* docs/results/datasets/table1/*
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path

import duckdb

from llm4marl.datasets.store import Dataset
from llm4marl.pipeline.options import EXPLORE, WAIT, parse
from llm4marl.pipeline.quality import step_agreement

Dist = tuple[tuple[str, ...], list[float]]
TEMPERATURES = (0.5, 1.0, 2.0, 3.0)


def favourite(options: tuple[str, ...], probs: list[float]) -> str:
    return options[max(range(len(probs)), key=lambda i: (probs[i], -i))]


def errand(option: str) -> str | None:
    """The object an option works on ("red door" for "open red door"); None for explore and wait."""
    if option in (EXPLORE, WAIT):
        return None
    target = parse(option).target
    return None if target is None else str(target)


def exclusive_errands(agents: dict[int, Dist], key: Callable[[str], str | None] = errand) -> dict[int, Dist]:
    order = sorted(agents, key=lambda a: (-max(agents[a][1]), a))
    taken: set[str] = set()
    out = {}
    for a in order:
        options, probs = agents[a][0], list(agents[a][1])
        while (k := key(best := favourite(options, probs))) is not None and k in taken and sum(probs) > 1e-12:
            probs[options.index(best)] = 0.0
        total = sum(probs) or 1.0
        probs = [p / total for p in probs]
        if (k := key(favourite(options, probs))) is not None:
            taken.add(k)
        out[a] = (options, probs)
    return out


def sharpen(dist: Dist, t: float) -> Dist:
    options, probs = dist
    powered = [p ** t for p in probs]
    total = sum(powered) or 1.0
    return options, [p / total for p in powered]


def log_likelihood(teacher: dict[tuple[str, int], Dist], dataset: Dataset) -> float:
    """Mean log-probability the teacher gives the chooser's option per agent-step (floor 1e-6)."""
    rows = duckdb.sql(f"""select context_id, agent, oracle_option, count(*)
                          from read_parquet({dataset.sql_glob("observations")}) group by all""").fetchall()
    total = n = 0.0
    for cid, agent, target, count in rows:
        if (found := teacher.get((cid, agent))) is None:
            continue
        options, probs = found
        total += count * math.log(max(probs[options.index(target)] if target in options else 0.0, 1e-6))
        n += count
    return total / n if n else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("datasets", type=Path, nargs="+", help="labelled dataset folders")
    args = parser.parse_args()
    for root in args.datasets:
        dataset = Dataset.open(root)
        rows = duckdb.sql(f"""select context_id, agent, round, options, probs
                              from read_parquet({dataset.sql_glob("labels")}) where valid""").fetchall()
        by_round: dict[int, dict[str, dict[int, Dist]]] = {}
        for cid, agent, round_, options, probs in rows:
            by_round.setdefault(round_, {}).setdefault(cid, {})[agent] = (tuple(options), list(probs))
        flat = {f"round {r}": {(c, a): d for c, agents in ctx.items() for a, d in agents.items()}
                for r, ctx in sorted(by_round.items())}
        flat["round 1, exclusive errands"] = {(c, a): d for c, agents in by_round[1].items()
                                              for a, d in exclusive_errands(agents).items()}
        print(f"{root}")
        for name, teacher in flat.items():
            a = step_agreement(teacher, dataset)
            print(f"  {name:<28} top-1 {a.top1:.3f}   mean P {a.mean_p:.3f}   "
                  f"mean log P {log_likelihood(teacher, dataset):6.2f}   ({a.n} agent-steps)")
        for t in TEMPERATURES:
            teacher = {k: sharpen(d, t) for k, d in flat["round 1"].items()}
            a = step_agreement(teacher, dataset)
            print(f"  round 1, p ** {t:<4}           mean P {a.mean_p:.3f}   "
                  f"mean log P {log_likelihood(teacher, dataset):6.2f}")


if __name__ == "__main__":
    main()
