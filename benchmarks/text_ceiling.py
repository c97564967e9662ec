"""How much more could a text that says what is in front of the agent tell? (issue 14, part 2)

The text-only ceiling per agent-step: group a dataset's rows by what a teacher reads and count how
often the chooser's option is the group's most frequent one -- the best any teacher reading only
that can agree with the chooser, step by step. Compared: today's text (v1: the (context, agent)),
v1 plus the cell in front of the agent (read off its stored view: type, colour, state), and v1 plus
every agent's front cell; with the number of distinct keys each gives (what labelling would cost).

    python benchmarks/text_ceiling.py docs/results/datasets/marl/RedBlueDoors-6x6 [DATA ...]
"""

from __future__ import annotations

import argparse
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
        "v1 text": ceiling(lambda r: (r[5], r[3])),
        "+ own front cell": ceiling(lambda r: (r[5], r[3], front[r[:4]])),
        "+ every agent's front cell": ceiling(lambda r: (r[5], r[3], tuple(joint[r[:3]]))),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data", nargs="+", type=Path)
    for data in parser.parse_args().data:
        n, result = ceilings(data)
        print(f"{data.name}: {n} agent-steps; " + "; ".join(f"{k} {c:.3f} ({keys} keys)"
                                                             for k, (c, keys) in result.items()))


if __name__ == "__main__":
    main()
