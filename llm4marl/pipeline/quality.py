"""How good is a teacher? Its agreement with the scripted chooser on the situations of a dataset.

The chooser's option depends on the full state, not only on the text an agent reads (in
RedBlueDoors whichever agent is nearer opens the red door), so one (context, agent) can carry several
``oracle_option``s. The target of a (context, agent) is its most frequent one; ``ceiling`` is the
share of its rows that agree with it: what a perfect text-only teacher would score.

The local chooser (``--teacher oracle-local``) decides on what each agent remembers, which its text
says, so its target is one option per (context, agent): :func:`local_targets` replays a dataset's
episodes (its seeds and recorded actions) to find them.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import duckdb

from llm4marl.datasets.store import Dataset
from llm4marl.errors import UserError

Key = tuple[str, int]  # (context_id, agent)


@dataclass(frozen=True)
class Target:
    option: str     # the chooser's most frequent option there
    share: float    # fraction of the rows where the chooser said exactly that
    rows: int


@dataclass(frozen=True)
class Agreement:
    top1: float     # how often the teacher's most probable option is the target
    mean_p: float   # mean probability the teacher gives the target
    n: int          # (context, agent) pairs compared


def oracle_targets(dataset: Dataset) -> dict[Key, Target]:
    """The chooser's most frequent option per (context, agent); a tie goes to the option first in
    alphabetical order (the rows are sorted: a grouping's come in any order)."""
    rows = duckdb.sql(f"""select context_id, agent, oracle_option, count(*)
                          from read_parquet({dataset.sql_glob("observations")}) group by all
                          order by all""").fetchall()
    counts: dict[Key, Counter[str]] = {}
    for cid, agent, option, n in rows:
        counts.setdefault((cid, agent), Counter())[option] += n
    out = {}
    for key, counter in counts.items():
        (option, n), total = counter.most_common(1)[0], sum(counter.values())
        out[key] = Target(option, n / total, total)
    return out


def agreement(teacher: Mapping[Key, tuple[Sequence[str], Sequence[float]]], targets: Mapping[Key, Target],
              keys: Sequence[Key] | None = None) -> Agreement:
    """Top-1 agreement and mean probability of the target over ``keys`` (default: all the teacher has)."""
    keys = list(teacher) if keys is None else list(keys)
    if not keys:
        return Agreement(float("nan"), float("nan"), 0)
    top1 = p_sum = 0.0
    for key in keys:
        options, probs = teacher[key]
        target = targets[key].option
        best = max(range(len(options)), key=lambda i: (probs[i], -i))
        top1 += options[best] == target
        p_sum += probs[options.index(target)] if target in options else 0.0
    return Agreement(top1 / len(keys), p_sum / len(keys), len(keys))


def baselines(options: Mapping[Key, Sequence[str]], targets: Mapping[Key, Target],
              keys: Sequence[Key]) -> dict[str, Agreement]:
    """The teachers any LLM must beat: always explore, uniform over the admissible options, always the
    longest option (what a length bias alone would pick), and the text-only ceiling."""
    explore = {k: (tuple(options[k]), [1.0 if o == "explore" else 0.0 for o in options[k]]) for k in keys}
    longest = {}
    for k in keys:
        best = max(range(len(options[k])), key=lambda i: (len(options[k][i]), -i))
        longest[k] = (tuple(options[k]), [1.0 if i == best else 0.0 for i in range(len(options[k]))])
    uniform = {k: (tuple(options[k]), [1.0 / len(options[k])] * len(options[k])) for k in keys}
    uniform_top1 = sum(1.0 / len(options[k]) for k in keys) / len(keys)  # expected, ties broken at random
    u = agreement(uniform, targets, keys)
    ceiling = sum(targets[k].share for k in keys) / len(keys)
    return {"always explore": agreement(explore, targets, keys),
            "uniform": Agreement(uniform_top1, u.mean_p, u.n),
            "always the longest option": agreement(longest, targets, keys),
            "text-only ceiling": Agreement(ceiling, ceiling, len(keys))}


def step_agreement(teacher: Mapping[Key, tuple[Sequence[str], Sequence[float]]], dataset: Dataset,
                   targets: Mapping[Key, Target] | None = None) -> Agreement:
    """Per agent-step top-1 agreement with the chooser over a dataset's observations (each row its
    own ``oracle_option``, or with ``targets`` its (context, agent)'s target, e.g. ``local_targets``),
    over the rows the teacher has a distribution for: how often the teacher's favourite is what the
    chooser did in the situations the data holds. Summed in a fixed order (a grouping's rows come
    in any order, and a float sum depends on it: two calls differed in the last bit)."""
    rows = duckdb.sql(f"""select context_id, agent, oracle_option, count(*)
                          from read_parquet({dataset.sql_glob("observations")}) group by all
                          order by all""").fetchall()
    top1 = p_sum = 0.0
    n = 0
    for cid, agent, target, count in rows:
        found = teacher.get((cid, agent))
        if found is None:
            continue
        if targets is not None:
            target = targets[(cid, agent)].option
        options, probs = found
        best = max(range(len(options)), key=lambda i: (probs[i], -i))
        top1 += count * (options[best] == target)
        p_sum += count * (probs[options.index(target)] if target in options else 0.0)
        n += count
    return Agreement(top1 / n, p_sum / n, n) if n else Agreement(float("nan"), float("nan"), 0)


def local_targets(dataset: Dataset) -> dict[Key, Target]:
    """The local chooser's option per (context, agent) of a dataset, found by replaying each of its
    episodes from its seed with the recorded actions (a UserError if a replay leaves the recorded
    situations: the dataset was made by other env code)."""
    from llm4marl.envs import make, resolve
    from llm4marl.pipeline.situation import SituationTracker

    env_spec = dataset.manifest["env"]
    defaults = resolve(env_spec["id"]).defaults  # the manifest holds them too; make() takes only the others
    rows = duckdb.sql(f"""select run, episode, step, agent, seed, action, context_id
                          from read_parquet({dataset.sql_glob("observations")})
                          order by run, episode, step, agent""").fetchall()
    env = make(env_spec["id"], **{k: v for k, v in env_spec.get("kwargs", {}).items()
                                  if k not in defaults or defaults[k] != v})
    names = env.possible_agents
    counts: dict[Key, Counter[str]] = {}
    tracker = None
    episode = None
    i = 0
    while i < len(rows):
        run, ep, step = rows[i][:3]
        j = i
        while j < len(rows) and rows[j][:3] == (run, ep, step):
            j += 1
        if (run, ep) != episode:
            episode = (run, ep)
            obs, _ = env.reset(seed=rows[i][4])
            tracker = SituationTracker(env, oracle="local", text_version=dataset.text_version)
            tracker.reset(obs)
        assert tracker is not None
        actions = {}
        for _, _, _, agent, _, action, cid in rows[i:j]:
            if cid != tracker.context_id:
                raise UserError(f"replaying episode {ep} of run {run} left its recorded situations at step {step}: "
                                f"the dataset was made by other env or text code; collect it again.")
            counts.setdefault((cid, agent), Counter())[tracker.oracle[agent]] += 1
            actions[names[agent]] = int(action)
        obs, *_ = env.step(actions)
        if env.agents:
            tracker.update(obs)
        i = j
    env.close()
    out = {}
    for key, counter in counts.items():
        (option, n), total = counter.most_common(1)[0], sum(counter.values())
        out[key] = Target(option, n / total, total)
    return out
