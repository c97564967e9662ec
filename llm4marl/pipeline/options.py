"""High-level options (the paper's "explore, goToObject, pickup, toggle, drop, wait") and which of
them make sense for what an agent has seen and holds.

An option is a short string such as ``"pick up red key"``; :func:`parse` turns it into an
:class:`Option`. :data:`VOCABULARY` lists every option string in a fixed order; datasets store it so
that labels made for one vocabulary are never read against another.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from multigrid.core.constants import State

from llm4marl.envs.memory import BALL, BOX, DOOR, KEY
from llm4marl.pipeline.text import COLOURS, object_name

VOCABULARY_VERSION = 1
PICKABLE = (KEY, BALL, BOX)
TARGETS = (*PICKABLE, DOOR)
OPEN, CLOSED, LOCKED = (State.open.to_index(), State.closed.to_index(), State.locked.to_index())

EXPLORE, WAIT = "explore", "wait"
GO_TO, PICK_UP, OPEN_VERB, DROP = "go to", "pick up", "open", "drop"


@dataclass(frozen=True)
class Option:
    verb: str  # explore | go to | pick up | open | drop | wait
    target: tuple[int, int] | None = None  # (type, colour) of the object, None for explore / wait

    def __str__(self) -> str:
        if self.target is None:
            return self.verb
        return f"{self.verb} {object_name(*self.target)}"


def _vocabulary() -> tuple[str, ...]:
    opts = [Option(EXPLORE)]
    opts += [Option(GO_TO, (t, c)) for t in TARGETS for c in range(len(COLOURS))]
    opts += [Option(PICK_UP, (t, c)) for t in PICKABLE for c in range(len(COLOURS))]
    opts += [Option(OPEN_VERB, (DOOR, c)) for c in range(len(COLOURS))]
    opts += [Option(DROP, (t, c)) for t in PICKABLE for c in range(len(COLOURS))]
    opts.append(Option(WAIT))
    return tuple(str(o) for o in opts)


#: Every option string, in canonical order (explore, go to, pick up, open, drop, wait).
VOCABULARY: tuple[str, ...] = _vocabulary()
_BY_NAME: dict[str, Option] = {}
for _t in TARGETS:
    for _c in range(len(COLOURS)):
        for _verb in (GO_TO, PICK_UP, OPEN_VERB, DROP):
            _o = Option(_verb, (_t, _c))
            _BY_NAME[str(_o)] = _o
_BY_NAME[EXPLORE], _BY_NAME[WAIT] = Option(EXPLORE), Option(WAIT)
_RANK = {name: i for i, name in enumerate(VOCABULARY)}


def parse(name: str) -> Option:
    """The :class:`Option` of an option string; ``KeyError`` names the string if it is unknown."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown option {name!r}") from None


def admissible(
    objects: Iterable[tuple[int, int, int]], carrying: tuple[int, int] | None
) -> tuple[str, ...]:
    """The options that make sense for an agent remembering ``objects`` ((type, colour, state)) and
    holding ``carrying`` ((type, colour) or None), in vocabulary order:

    - explore and wait, always;
    - go to X, for every remembered key, ball, box or door;
    - pick up X, for every remembered key, ball or box, when the hands are empty;
    - open D, for every closed door, and for a locked one only while holding its key;
    - drop X, for the object held.
    """
    names = {EXPLORE, WAIT}
    for t, c, s in objects:
        if t not in TARGETS:
            continue
        names.add(f"{GO_TO} {object_name(t, c)}")
        if t in PICKABLE and carrying is None:
            names.add(f"{PICK_UP} {object_name(t, c)}")
        if t == DOOR and (s == CLOSED or (s == LOCKED and carrying == (KEY, c))):
            names.add(f"{OPEN_VERB} {object_name(t, c)}")
    if carrying is not None and carrying[0] in PICKABLE:
        names.add(f"{DROP} {object_name(*carrying)}")
    return tuple(sorted(names, key=_RANK.__getitem__))
