"""What the exploratory episodes say about the options: which of them, taken in a situation, ended
the episode in failure.

Stage one's episodes are executions of options (the ``option`` column: what each agent's skill was
doing at each step). An execution is a run of consecutive steps of one agent with the same option;
it *failed* if it lasted to the last step of an episode that ended terminated, not truncated, with no
reward, and that agent's own action there ended it: the episode replayed from its seed with the
recorded actions, that one agent's last action replaced by the no-op, does not end (so an agent that
was only standing by when another opened the wrong door is not blamed). An option fails in a
situation (context, agent) when at least ``min_share`` of its executions through that situation
failed.

It is the environment's word, not a teacher's: no chooser and no LLM is asked. ``train
--avoid-failures`` takes those options out of the teacher's distribution in those situations (e.g. on
RedBlueDoors "open blue door" before the agent has seen the red door open, which the embedded LLM
favours there and which ends the episode).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import duckdb

from llm4marl.datasets.store import Dataset
from llm4marl.envs.adapter import NOOP, GridParallelEnv
from llm4marl.errors import UserError

Key = tuple[str, int]  # (context_id, agent)


def failing_options(dataset: Dataset, min_share: float = 0.5) -> dict[Key, frozenset[str]]:
    """(context_id, agent) -> the options that failed there (see the module doc); situations with
    none are left out."""
    from llm4marl.envs import make, resolve

    if not 0 < min_share <= 1:
        raise ValueError(f"min_share must be in (0, 1], not {min_share}")
    rows = duckdb.sql(f"""select run, episode, step, agent, seed, action, context_id, option, reward, terminated,
                                 truncated
                          from read_parquet({dataset.sql_glob("observations")})
                          order by run, episode, step, agent""").fetchall()
    env_spec = dataset.manifest["env"]
    defaults = resolve(env_spec["id"]).defaults
    env = make(env_spec["id"], **{k: v for k, v in env_spec.get("kwargs", {}).items()
                                  if k not in defaults or defaults[k] != v})
    executions: dict[Key, Counter[str]] = {}
    failures: dict[Key, Counter[str]] = {}
    start = 0
    while start < len(rows):
        end = start
        while end < len(rows) and rows[end][:2] == rows[start][:2]:
            end += 1
        episode = rows[start:end]
        last_step = episode[-1][2]
        last = [r for r in episode if r[2] == last_step]
        failed = (any(r[9] for r in last) and not any(r[10] for r in last) and sum(r[8] for r in last) <= 0)
        blamed = _blamed(env, episode, last_step) if failed else set()
        by_agent: dict[int, list[tuple]] = {}
        for r in episode:
            by_agent.setdefault(r[3], []).append(r)
        for agent, steps in by_agent.items():
            runs = _runs(steps)
            for i, (option, contexts) in enumerate(runs):
                fatal = agent in blamed and i == len(runs) - 1 and steps[-1][2] == last_step
                for cid in contexts:
                    executions.setdefault((cid, agent), Counter())[option] += 1
                    if fatal:
                        failures.setdefault((cid, agent), Counter())[option] += 1
        start = end
    env.close()
    out = {}
    for key, failed_counts in failures.items():
        bad = frozenset(o for o, n in failed_counts.items() if n >= min_share * executions[key][o])
        if bad:
            out[key] = bad
    return out


def _runs(steps: Sequence[tuple]) -> list[tuple[str, list[str]]]:
    """One agent's steps (in order) as runs of one option: (option, the distinct contexts it passed)."""
    runs: list[tuple[str, list[str]]] = []
    for r in steps:
        option, cid = r[7], r[6]
        if runs and runs[-1][0] == option:
            if cid not in runs[-1][1]:
                runs[-1][1].append(cid)
        else:
            runs.append((option, [cid]))
    return runs


def _blamed(env: GridParallelEnv, episode: Sequence[tuple], last_step: int) -> set[int]:
    """The agents whose own last action ended the failed ``episode``: replayed with it replaced by the
    no-op, the episode does not end there."""
    names = env.possible_agents
    joint: dict[int, dict[str, int]] = {}
    for r in episode:
        joint.setdefault(r[2], {})[names[r[3]]] = int(r[5])
    out = set()
    for agent in {r[3] for r in episode if r[2] == last_step}:
        env.reset(seed=episode[0][4])
        ended = False  # at the last step
        for step in sorted(joint):
            if not env.agents:
                raise UserError(f"replaying episode {episode[0][1]} of run {episode[0][0]} ended it before step "
                                f"{step}, its recorded end: the dataset was made by other env code; collect it again.")
            actions = dict(joint[step])
            if step == last_step:
                actions[names[agent]] = NOOP
            _, _, term, _, _ = env.step(actions)
            ended = any(term.values())
        if not ended:
            out.add(agent)
    return out
