"""How much more could a text that says more tell? (issue 14, part 2)

The text-only ceiling per agent-step: group a dataset's rows by what a teacher reads and count how
often the chooser's option is the group's most frequent one -- the best any teacher reading only
that can agree with the chooser, step by step. Compared: the dataset's text (the (context, agent)),
that plus the cell in front of the agent (read off its stored view: type, colour, state), and that
plus every agent's front cell; with the number of distinct keys each gives (what labelling would cost).

    python benchmarks/text_ceiling.py docs/results/datasets/marl/RedBlueDoors-6x6 [DATA ...]

``--fresh ENV [ENV ...]`` collects fresh exploratory data (skills policy, ``--episodes``, ``--seed``)
in text version 1 and in text version 2 (who is nearest to each door and key) from the same episodes,
and measures both:

    python benchmarks/text_ceiling.py --fresh RedBlueDoors-6x6 LockedHallway-2Rooms LockedHallway-4Rooms
"""

from __future__ import annotations

import argparse
import tempfile
from collections import Counter, defaultdict
from collections.abc import Callable
from pathlib import Path

import duckdb
import numpy as np


def ceilings(data: Path) -> tuple[int, dict[str, tuple[float, int]]]:
    rows = duckdb.sql(f"""select run, episode, step, agent, obs, context_id, oracle_option
                          from read_parquet('{data}/observations/*.parquet')""").fetchall()
    front: dict[tuple, tuple[int, ...]] = {}
    for run, episode, step, agent, obs, _, _ in rows:
        image = np.frombuffer(obs, np.uint8)
        size = round((len(image) // 3) ** 0.5)
        # the view is egocentric: the agent at the middle of the bottom row, facing up
        front[(run, episode, step, agent)] = tuple(int(v) for v in image.reshape(size, size, 3)[size // 2, size - 2])
    joint: dict[tuple, list] = defaultdict(list)
    for (run, episode, step, _agent), cell in sorted(front.items()):
        joint[(run, episode, step)].append(cell)

    def ceiling(key: Callable[[tuple], tuple]) -> tuple[float, int]:
        groups: dict[tuple, Counter] = defaultdict(Counter)
        for row in rows:
            groups[key(row)][row[6]] += 1
        return sum(c.most_common(1)[0][1] for c in groups.values()) / len(rows), len(groups)

    return len(rows), {
        "its text": ceiling(lambda r: (r[5], r[3])),
        "+ own front cell": ceiling(lambda r: (r[5], r[3], front[r[:4]])),
        "+ every agent's front cell": ceiling(lambda r: (r[5], r[3], tuple(joint[r[:3]]))),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data", nargs="*", type=Path)
    parser.add_argument("--fresh", nargs="*", default=[], help="envs to collect fresh data of, in text v1 and v2")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--seed", type=int, default=1000)
    args = parser.parse_args()
    datasets = [(d.name, d) for d in args.data]
    if args.fresh:
        from llm4marl.pipeline.collect import CollectConfig, collect

        tmp = Path(tempfile.mkdtemp())
        for env in args.fresh:
            for text in (1, 2):
                out = tmp / f"{env}-text{text}"
                collect(CollectConfig(env=env, out=out, episodes=args.episodes, seed=args.seed, text=text))
                datasets.append((f"{env}, text v{text}", out))
    for name, data in datasets:
        n, result = ceilings(data)
        print(f"{name}: {n} agent-steps; " + "; ".join(f"{k} {c:.3f} ({keys} keys)" for k, (c, keys) in result.items()))


if __name__ == "__main__":
    main()
