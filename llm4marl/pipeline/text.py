"""The text observation c(s) the LLM reads, in the paper's Fig. 2 form, and its stable context id.

    You are agent 1. Agent 1 sees a red key, a locked blue door and agent 2, and holds nothing.

Text version 2 (``--text 2``, for envs of two or more agents) adds who is nearest to each door and
key the agent remembers, which is how the scripted chooser shares out the errands (in RedBlueDoors
the agent nearer the red door opens it):

    You are agent 1. Agent 1 sees a closed red door and a closed blue door, and holds nothing.
    Agent 2 is nearest to the red door. Agent 1 is nearest to the blue door.

The text is canonical: objects come in a fixed order (keys, balls, boxes, doors, goals, lava; then by
colour in multigrid's order, then by state), equal objects are counted once with a number word, so
equal situations give equal text. Agents are numbered from 1, as in the paper (PettingZoo id
``agent_0`` is "agent 1"). What an agent "sees" is what it remembers (see
:mod:`llm4marl.envs.memory`), plus the other agents in its current view and what they hold.
"""

from __future__ import annotations

import hashlib
from collections import Counter
from collections.abc import Iterable, Sequence

from multigrid.core.constants import Color, State, Type

from llm4marl.envs.memory import BALL, BOX, DOOR, GOAL, KEY, LAVA

#: The order in which object kinds are listed.
KIND_ORDER = (KEY, BALL, BOX, DOOR, GOAL, LAVA)
_NUMBERS = {2: "two", 3: "three", 4: "four", 5: "five", 6: "six", 7: "seven", 8: "eight", 9: "nine"}
COLOURS = tuple(c.value for c in Color)
TEXT_VERSIONS = (1, 2)
CONTEXT_ID_CHARS = 16  # hex characters of sha256 kept: 64 bits, no collision at dataset sizes


def object_name(type_idx: int, colour_idx: int) -> str:
    """``"red key"``, ``"blue door"``, ``"lava"`` (lava has no colour in the text)."""
    kind = Type.from_index(type_idx).value
    return kind if type_idx == LAVA else f"{COLOURS[colour_idx]} {kind}"


def _phrase(type_idx: int, colour_idx: int, state_idx: int, count: int = 1) -> str:
    name = object_name(type_idx, colour_idx)
    if type_idx == DOOR:
        name = f"{State.from_index(state_idx).value} {name}"
    if type_idx == LAVA:
        return "lava" if count == 1 else f"{_NUMBERS.get(count, str(count))} lava tiles"
    if count > 1:
        return f"{_NUMBERS.get(count, str(count))} {name}s"
    return ("an " if name[0] in "aeiou" else "a ") + name


def holding_phrase(carrying: tuple[int, int] | None) -> str:
    return "nothing" if carrying is None else _phrase(carrying[0], carrying[1], 0)


def _join(items: Sequence[str]) -> str:
    if len(items) <= 1:
        return "".join(items)
    return ", ".join(items[:-1]) + " and " + items[-1]


def describe(
    agent: int,
    objects: Iterable[tuple[int, int, int]],
    carrying: tuple[int, int] | None,
    others: Iterable[tuple[int, tuple[int, int] | None]] = (),
    nearest: Sequence[tuple[int, int, int]] = (),
) -> str:
    """The text of agent ``agent`` (0-based) that remembers ``objects`` ((type, colour, state)
    triples), holds ``carrying`` ((type, colour) or None) and sees ``others``: (agent, carrying).
    ``nearest`` (text version 2): (type, colour, nearest agent) of the doors and keys it remembers."""
    counts = Counter(objects)
    rank = {kind: i for i, kind in enumerate(KIND_ORDER)}
    ordered = sorted((o for o in counts if o[0] in rank), key=lambda o: (rank[o[0]], o[1], o[2]))
    items = [_phrase(*o, count=counts[o]) for o in ordered]
    for other, held in sorted(others, key=lambda x: x[0]):
        items.append(f"agent {other + 1}" + ("" if held is None else f" holding {holding_phrase(held)}"))
    me = f"Agent {agent + 1}"
    seen = _join(items) if items else "nothing"
    text = f"You are agent {agent + 1}. {me} sees {seen}, and holds {holding_phrase(carrying)}."
    return text + nearest_sentences(nearest) if nearest else text


def nearest_sentences(nearest: Sequence[tuple[int, int, int]]) -> str:
    """`` Agent 2 is nearest to the red door. Agent 1 is nearest to the blue key and the blue door.``:
    one sentence per agent, agents in order, objects in the text's order."""
    rank = {kind: i for i, kind in enumerate(KIND_ORDER)}
    by_agent: dict[int, list[str]] = {}
    for t, c, b in sorted(nearest, key=lambda o: (rank.get(o[0], len(rank)), o[1])):
        by_agent.setdefault(b, []).append(f"the {object_name(t, c)}")
    return "".join(f" Agent {b + 1} is nearest to {_join(things)}." for b, things in sorted(by_agent.items()))


def context_id(texts: Sequence[str], version: int = 1) -> str:
    """Stable id of a joint situation: sha256 of the agents' texts joined by newlines (same on every
    process and machine, unlike ``hash``), as 16 hex characters. Versions after 1 hash their number
    first, so a text that reads the same in two versions still has an id per version."""
    joined = "\n".join(texts) if version == 1 else f"text v{version}\n" + "\n".join(texts)
    return hashlib.sha256(joined.encode("utf-8")).hexdigest()[:CONTEXT_ID_CHARS]
