"""The scripted chooser ("oracle"): the right option for every agent, read off the full state.

It knows what no agent knows (where every key is, which door is locked, who is nearest), assigns
the work so that agents do not get in each other's way (one opener per door: two agents toggling
one door in the same step open and re-close it), and is limited to what each agent can act on: an
option whose object the agent has never seen becomes ``explore``, and an option not admissible for
the agent becomes ``explore`` too. Rolled out with the skills it solves every registered world
(tests and ``benchmarks/oracle.py``): the ceiling any teacher can reach.

A chooser is ``choose(world, seen, carrying) -> list[str]``, keyed by the env spec's ``family``.
Add yours with :func:`register_chooser`.

A *local* chooser (``--teacher oracle-local``) decides for one agent on what that agent remembers
alone -- the objects of its own map with their last seen state, what it holds, its index -- and
coordinates by index, not by who is nearest: so a student that sees only its own view and memory can
predict it, which the full-state chooser is not (on RedBlueDoors the full-state chooser tells the
agent waiting at the blue door to open it the moment the red door opens behind its back). It is
``choose(agent, objects, held) -> str``, or ``choose(agent, objects, held, memory) -> str`` where it
also needs where the objects lie (``memory``: the agent's own remembered map, width x height x
(type, colour, state), ``envs.memory``; register it with ``reads_map=True``); add yours with
:func:`register_local_chooser`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from multigrid.base import MultiGridEnv
from multigrid.core.constants import Color

from llm4marl.envs.memory import BALL, BOX, DOOR, KEY
from llm4marl.errors import UserError
from llm4marl.pipeline.options import CLOSED, EXPLORE, LOCKED, OPEN, WAIT
from llm4marl.pipeline.text import object_name

Seen = frozenset[tuple[int, int]]  # (type, colour) of the objects an agent remembers
Held = tuple[int, int] | None
Chooser = Callable[[MultiGridEnv, Sequence[Seen], Sequence[Held]], list[str]]
Remembered = Sequence[tuple[int, int, int]]  # (type, colour, last seen state) of an agent's remembered objects
LocalChooser = Callable[..., str]  # (agent, Remembered, Held[, memory map]) -> option

RED, BLUE = Color.red.to_index(), Color.blue.to_index()


def _positions(world: MultiGridEnv) -> np.ndarray:
    return np.asarray(world.agent_states.pos)


def _objects(world: MultiGridEnv, kind: int) -> dict[int, tuple[int, int, int]]:
    """colour -> (x, y, state) of the objects of one kind lying on the grid."""
    state = world.grid.state
    xs, ys = np.nonzero(state[..., 0] == kind)
    return {int(state[x, y, 1]): (int(x), int(y), int(state[x, y, 2])) for x, y in zip(xs, ys, strict=True)}


def _dist(pos: np.ndarray, a: int, cell: tuple[int, ...]) -> int:
    return abs(int(pos[a, 0]) - cell[0]) + abs(int(pos[a, 1]) - cell[1])


def _seen_or_explore(option: str, target: tuple[int, int], seen: Seen) -> str:
    return option if target in seen else EXPLORE


def _assign(tasks: list[tuple[str, tuple[int, int], tuple[int, ...]]], free: list[int],
            pos: np.ndarray, seen: Sequence[Seen], out: list[str]) -> None:
    """Give each task (option, target, cell), in order, to the nearest free agent that has seen its
    object (or, if none has, to the nearest free agent, who will explore)."""
    for option, target, cell in tasks:
        if not free:
            return
        a = min(free, key=lambda i: (target not in seen[i], _dist(pos, i, cell), i))
        free.remove(a)
        out[a] = _seen_or_explore(option, target, seen[a])


def choose_doorkey(world: MultiGridEnv, seen: Sequence[Seen], carrying: Sequence[Held]) -> list[str]:
    colour = world.door.color.to_index()
    key, door = (KEY, colour), (DOOR, colour)
    out = [WAIT] * world.num_agents
    free = []
    for a, held in enumerate(carrying):
        if held == key:
            out[a] = _seen_or_explore(f"open {object_name(*door)}", door, seen[a])
        elif held is not None:
            out[a] = f"drop {object_name(*held)}"
        else:
            free.append(a)
    keys = _objects(world, KEY)
    if colour in keys:
        _assign([(f"pick up {object_name(*key)}", key, keys[colour])], free, _positions(world), seen, out)
    return out


def choose_redbluedoors(world: MultiGridEnv, seen: Sequence[Seen], carrying: Sequence[Held]) -> list[str]:
    pos = _positions(world)
    red, blue = (DOOR, RED), (DOOR, BLUE)
    first, then = (red, blue) if not world.red_door.is_open else (blue, None)
    door_obj = world.red_door if first == red else world.blue_door
    out = [EXPLORE] * world.num_agents
    openers = [a for a in range(world.num_agents) if first in seen[a]]
    if openers:
        opener = min(openers, key=lambda a: (_dist(pos, a, door_obj.cur_pos), a))
        for a in range(world.num_agents):
            if a == opener:
                out[a] = f"open {object_name(*first)}"
            elif then is None:
                out[a] = WAIT
            else:
                out[a] = _seen_or_explore(f"go to {object_name(*then)}", then, seen[a])
    return out


def choose_lockedhallway(world: MultiGridEnv, seen: Sequence[Seen], carrying: Sequence[Held]) -> list[str]:
    pos = _positions(world)
    doors = _objects(world, DOOR)  # colour -> (x, y, state); one door per colour
    locked = {c for c, (_, _, s) in doors.items() if s == LOCKED}
    room_door = {id(room): Color(colour).to_index() for colour, room in world.rooms.items()}
    out = [WAIT] * world.num_agents
    claimed: set[int] = set()
    free = []
    for a, held in enumerate(carrying):
        if held is None:
            free.append(a)
        elif held[0] == KEY and held[1] in locked:
            claimed.add(held[1])
            out[a] = _seen_or_explore(f"open {object_name(DOOR, held[1])}", (DOOR, held[1]), seen[a])
        else:
            out[a] = f"drop {object_name(*held)}"
    tasks = []
    for colour, (x, y, _) in _objects(world, KEY).items():
        if colour not in locked or colour in claimed:
            continue
        behind = room_door.get(id(world.room_from_pos(x, y)))  # None: the key lies in the hallway
        if behind is None or doors[behind][2] == OPEN:  # hallway or an open room
            tasks.append((f"pick up {object_name(KEY, colour)}", (KEY, colour), (x, y)))
        elif behind not in locked:  # an unlocked room someone closed again
            tasks.append((f"open {object_name(DOOR, behind)}", (DOOR, behind), doors[behind][:2]))
    # agents that know where the object is first, then nearest (agent, task) pairs
    while free and tasks:
        a, t = min(((a, t) for a in free for t in tasks),
                   key=lambda p: (p[1][1] not in seen[p[0]], _dist(pos, p[0], p[1][2]), p))
        free.remove(a)
        tasks.remove(t)
        out[a] = _seen_or_explore(t[0], t[1], seen[a])
    return out


def choose_blockedunlockpickup(world: MultiGridEnv, seen: Sequence[Seen], carrying: Sequence[Held]) -> list[str]:
    pos = _positions(world)
    out = [WAIT] * world.num_agents
    if any(h is not None and h[0] == BOX for h in carrying):
        return out
    (dcolour, (dx, dy, dstate)), = _objects(world, DOOR).items()
    door = (DOOR, dcolour)
    balls = _objects(world, BALL)
    blocking = next((c for c, (x, y, _) in balls.items() if (x, y) == (dx - 1, dy)), None)
    free = []
    for a, held in enumerate(carrying):
        if held is None:
            free.append(a)
        elif held == (KEY, dcolour) and dstate == LOCKED:
            out[a] = WAIT if blocking is not None else _seen_or_explore(
                f"open {object_name(*door)}", door, seen[a])
        else:
            out[a] = f"drop {object_name(*held)}"
    tasks = []
    if blocking is not None:
        tasks.append((f"pick up {object_name(BALL, blocking)}", (BALL, blocking), (dx - 1, dy)))
    keys = _objects(world, KEY)
    if dstate == LOCKED and dcolour in keys:
        tasks.append((f"pick up {object_name(KEY, dcolour)}", (KEY, dcolour), keys[dcolour]))
    if dstate == CLOSED:  # unlocked but closed again
        tasks.append((f"open {object_name(*door)}", door, (dx, dy)))
    if dstate == OPEN:
        box = world.obj.color.to_index()
        boxes = _objects(world, BOX)
        if box in boxes:
            tasks.append((f"pick up {object_name(BOX, box)}", (BOX, box), boxes[box]))
    _assign(tasks, free, pos, seen, out)
    return out


def choose_redbluedoors_local(agent: int, objects: Remembered, held: Held) -> str:
    """Agent 0 opens the red door, the others go to it; whoever has seen it open opens the blue one.
    (Twice the chooser's steps, 13 against 7 on average, and as sure: the trigger for the blue door
    is something its opener saw.)"""
    state = {(t, c): s for t, c, s in objects}
    red, blue = state.get((DOOR, RED)), state.get((DOOR, BLUE))
    if red is None:
        return EXPLORE
    if red != OPEN:
        return f"open {object_name(DOOR, RED)}" if agent == 0 else f"go to {object_name(DOOR, RED)}"
    return EXPLORE if blue is None else f"open {object_name(DOOR, BLUE)}"


_CHOOSERS: dict[str, Chooser] = {
    "doorkey": choose_doorkey,
    "redbluedoors": choose_redbluedoors,
    "lockedhallway": choose_lockedhallway,
    "blockedunlockpickup": choose_blockedunlockpickup,
}


def register_chooser(family: str, chooser: Chooser) -> None:
    _CHOOSERS[family] = chooser


def chooser_for(family: str) -> Chooser:
    try:
        return _CHOOSERS[family]
    except KeyError:
        raise KeyError(f"no scripted chooser for env family {family!r}; known: {sorted(_CHOOSERS)}") from None


def choose_doorkey_local(agent: int, objects: Remembered, held: Held) -> str:
    """Pick up the key once seen, then open the door once seen (the chooser's rule, for any agent)."""
    door = next(((t, c) for t, c, _ in objects if t == DOOR), None)
    if held is not None:
        if held[0] == KEY:
            return EXPLORE if door is None else f"open {object_name(*door)}"
        return f"drop {object_name(*held)}"
    key = next(((t, c) for t, c, _ in objects if t == KEY), None)
    return EXPLORE if key is None else f"pick up {object_name(*key)}"


def choose_lockedhallway_local(agent: int, objects: Remembered, held: Held) -> str:
    """Holding a key: open its door once seen locked, drop it once that door is open. Hands empty:
    pick up a remembered key whose door is locked or not seen yet -- agent i the i-th of them (mod
    their number), so two agents that remember the same keys go for different ones. With two to four
    agents it solves every episode (``benchmarks/oracle.py --chooser local``); with one agent on
    LockedHallway-4Rooms / -6Rooms 0.92 / 0.84 of them: the key it goes for can lie behind another
    key in a narrow room, where the full-state chooser takes the nearest reachable one."""
    doors = {c: s for t, c, s in objects if t == DOOR}
    if held is not None:
        if held[0] == KEY and doors.get(held[1]) == LOCKED:
            return f"open {object_name(DOOR, held[1])}"
        if held[0] == KEY and held[1] not in doors:
            return EXPLORE
        return f"drop {object_name(*held)}"
    wanted = sorted({c for t, c, _ in objects if t == KEY and doors.get(c, LOCKED) == LOCKED})
    return f"pick up {object_name(KEY, wanted[agent % len(wanted)])}" if wanted else EXPLORE


def choose_blockedunlockpickup_local(agent: int, objects: Remembered, held: Held, memory: np.ndarray) -> str:
    """The chooser's order on what the agent remembers: move the ball it last saw in front of the
    door (the cell left of it, where the world puts it), pick up the key while the door is locked,
    open it, pick up the box behind it; holding anything else, drop it; holding the box, wait. A key
    holder that remembers the door blocked goes to look at the ball (agent 0, which moves balls, puts
    the key down instead). With several agents free ones split the tasks by index (agent i the i-th,
    mod their number)."""
    if held is not None and held[0] == BOX:
        return WAIT
    doors = [(c, s) for t, c, s in objects if t == DOOR]
    if not doors:
        return f"drop {object_name(*held)}" if held is not None and held[0] != KEY else EXPLORE
    (dcolour, dstate), door = doors[0], (DOOR, doors[0][0])
    xs, ys = np.nonzero(memory[..., 0] == DOOR)
    dx, dy = int(xs[0]), int(ys[0])
    blocking = (int(memory[dx - 1, dy, 1]) if dx > 0 and memory[dx - 1, dy, 0] == BALL else None)
    if held is not None:
        if held == (KEY, dcolour) and dstate == LOCKED:
            if blocking is None:
                return f"open {object_name(*door)}"
            # the ball is in the way as last seen: agent 0 puts the key down and moves it (one agent
            # alone must), any other goes to look (another may have moved it: what it remembers is old)
            return f"drop {object_name(*held)}" if agent == 0 else f"go to {object_name(BALL, blocking)}"
        return f"drop {object_name(*held)}"
    remembered = {(t, c) for t, c, _ in objects}
    tasks = []
    if blocking is not None:
        tasks.append(f"pick up {object_name(BALL, blocking)}")
    if dstate == LOCKED:
        key = (KEY, dcolour)
        tasks.append(f"pick up {object_name(*key)}" if key in remembered else EXPLORE)
    elif dstate == CLOSED:
        tasks.append(f"open {object_name(*door)}")
    else:
        box = next(((t, c) for t, c in sorted(remembered) if t == BOX), None)
        tasks.append(EXPLORE if box is None else f"pick up {object_name(*box)}")
    return tasks[agent % len(tasks)]


_LOCAL_CHOOSERS: dict[str, LocalChooser] = {
    "doorkey": choose_doorkey_local,
    "redbluedoors": choose_redbluedoors_local,
    "lockedhallway": choose_lockedhallway_local,
    "blockedunlockpickup": choose_blockedunlockpickup_local,
}
#: the families whose local chooser also reads the agent's remembered map (its fourth argument)
_READS_MAP: set[str] = {"blockedunlockpickup"}


#: the env families that have a local chooser (a view of the registry)
LOCAL_FAMILIES = _LOCAL_CHOOSERS.keys()


def register_local_chooser(family: str, chooser: LocalChooser, reads_map: bool = False) -> None:
    """``chooser(agent, objects, held)``, or with ``reads_map`` ``chooser(agent, objects, held, memory)``."""
    _LOCAL_CHOOSERS[family] = chooser
    (_READS_MAP.add if reads_map else _READS_MAP.discard)(family)


def local_reads_map(family: str) -> bool:
    return family in _READS_MAP


def local_chooser_for(family: str) -> LocalChooser:
    """The family's local chooser; a UserError naming the families that have one if it has none."""
    try:
        return _LOCAL_CHOOSERS[family]
    except KeyError:
        raise UserError(f"--teacher oracle-local: no local chooser for the {family!r} envs yet (there is one for "
                        f"{', '.join(sorted(_LOCAL_CHOOSERS))}); use --teacher oracle, the full-state "
                        f"chooser.") from None
