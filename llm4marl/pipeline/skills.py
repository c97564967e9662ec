"""Scripted skills: each option gives a primitive action at every step, planned over the agent's
remembered map (never over cells it has not seen, never into lava).

- go to X: breadth-first search to a walkable cell next to X, then turn to face it (then ``done``);
- pick up X / open D: go to the object first, then ``pickup`` / ``toggle``;
- drop X: go to face an empty cell that is not next to a door (a key dropped there would block
  it) and holds no agent, then ``drop``;
- explore: head for the nearest cell next to one never seen (closed doors are walls here: exploring
  must never open a door, RedBlueDoors punishes the wrong one); with nothing left to see, go and
  look again at the shut doors and objects it saw longest ago (another agent may have opened or
  moved them since), else turn;
- wait: ``done``, a no-op.

A skill whose target cannot be reached on the remembered map explores instead. The skills are
deterministic: pi_k(a|s) is one-hot on :func:`skill_action`.
"""

from __future__ import annotations

from collections.abc import Callable

import numba as nb
import numpy as np
from multigrid.core.actions import Action

from llm4marl.envs.memory import BALL, BOX, DIR_VEC, DOOR, EMPTY, FLOOR, GOAL, KEY, UNSEEN
from llm4marl.pipeline.options import DROP, EXPLORE, GO_TO, OPEN, OPEN_VERB, PICK_UP, WAIT, Option

LEFT, RIGHT, FORWARD = int(Action.left), int(Action.right), int(Action.forward)
PICKUP, DROP_ACTION, TOGGLE, NOOP = (int(Action.pickup), int(Action.drop), int(Action.toggle),
                                     int(Action.done))
ARRIVED, UNREACHABLE = -1, -2


@nb.njit(cache=True)
def walkable(memory):  # pragma: no cover - compiled
    """Cells the agent knows it can stand on: empty, floor, goal, open doors (never lava)."""
    width, height = memory.shape[0], memory.shape[1]
    out = np.zeros((width, height), dtype=np.bool_)
    for x in range(width):
        for y in range(height):
            t = memory[x, y, 0]
            out[x, y] = t == EMPTY or t == FLOOR or t == GOAL or (t == DOOR and memory[x, y, 2] == OPEN)
    return out


@nb.njit(cache=True)
def approach(passable, targets, px, py, d):  # pragma: no cover - compiled
    """The action that brings an agent at (px, py) facing ``d`` to face a target cell: ARRIVED if it
    already does, UNREACHABLE if no walkable path leads next to one."""
    width, height = passable.shape
    fx, fy = px + DIR_VEC[d, 0], py + DIR_VEC[d, 1]
    if 0 <= fx < width and 0 <= fy < height and targets[fx, fy]:
        return ARRIVED
    dist = np.full((width, height), -1, dtype=np.int64)
    queue = np.empty((width * height, 2), dtype=np.int64)
    head, tail = 0, 0
    for x in range(width):
        for y in range(height):
            if not passable[x, y]:
                continue
            for k in range(4):
                nx, ny = x + DIR_VEC[k, 0], y + DIR_VEC[k, 1]
                if 0 <= nx < width and 0 <= ny < height and targets[nx, ny]:
                    dist[x, y] = 0
                    queue[tail, 0], queue[tail, 1] = x, y
                    tail += 1
                    break
    while head < tail:
        x, y = queue[head, 0], queue[head, 1]
        head += 1
        for k in range(4):
            nx, ny = x + DIR_VEC[k, 0], y + DIR_VEC[k, 1]
            if 0 <= nx < width and 0 <= ny < height and passable[nx, ny] and dist[nx, ny] < 0:
                dist[nx, ny] = dist[x, y] + 1
                queue[tail, 0], queue[tail, 1] = nx, ny
                tail += 1
    here = dist[px, py]
    if here < 0:
        return UNREACHABLE
    turns = ((d + 1) % 4, (d + 3) % 4, (d + 2) % 4)  # right, left, behind (turn left twice)
    if here == 0:  # next to a target, not facing it: turn towards it
        for k in turns:
            nx, ny = px + DIR_VEC[k, 0], py + DIR_VEC[k, 1]
            if 0 <= nx < width and 0 <= ny < height and targets[nx, ny]:
                return 1 if k == turns[0] else 0
    if 0 <= fx < width and 0 <= fy < height and passable[fx, fy] and dist[fx, fy] == here - 1:
        return 2
    for k in turns:
        nx, ny = px + DIR_VEC[k, 0], py + DIR_VEC[k, 1]
        if 0 <= nx < width and 0 <= ny < height and passable[nx, ny] and dist[nx, ny] == here - 1:
            return 1 if k == turns[0] else 0
    return UNREACHABLE


@nb.njit(cache=True)
def object_cells(memory, t, c):  # pragma: no cover - compiled
    """Cells remembered to hold an object of type ``t`` and colour ``c``."""
    width, height = memory.shape[0], memory.shape[1]
    out = np.zeros((width, height), dtype=np.bool_)
    for x in range(width):
        for y in range(height):
            out[x, y] = memory[x, y, 0] == t and memory[x, y, 1] == c
    return out


@nb.njit(cache=True)
def drop_cells(memory, occupied):  # pragma: no cover - compiled
    """Empty remembered cells with no agent and no door beside them."""
    width, height = memory.shape[0], memory.shape[1]
    out = np.zeros((width, height), dtype=np.bool_)
    for x in range(width):
        for y in range(height):
            if memory[x, y, 0] != EMPTY or occupied[x, y]:
                continue
            ok = True
            for k in range(4):
                nx, ny = x + DIR_VEC[k, 0], y + DIR_VEC[k, 1]
                if 0 <= nx < width and 0 <= ny < height and memory[nx, ny, 0] == DOOR:
                    ok = False
            out[x, y] = ok
    return out


@nb.njit(cache=True)
def _explore_kernel(passable, memory, seen_at, use_seen, x, y, d):  # pragma: no cover - compiled
    width, height = passable.shape
    unseen = np.zeros((width, height), dtype=np.bool_)
    for i in range(width):
        for j in range(height):
            unseen[i, j] = memory[i, j, 0] == UNSEEN
    action = approach(passable, unseen, x, y, d)
    if action >= 0 or not use_seen:
        return action if action >= 0 else 0
    # Nothing unseen within reach, but what is remembered may be stale (a door another agent has
    # opened, a key it has taken away): go and look again at what blocks the way, oldest first.
    now = seen_at.max()
    blocking = np.zeros((width, height), dtype=np.bool_)
    for i in range(width):
        for j in range(height):
            t = memory[i, j, 0]
            shut = t == DOOR and memory[i, j, 2] != OPEN
            blocking[i, j] = (shut or t == KEY or t == BALL or t == BOX) and seen_at[i, j] < now
    for _ in range(4):  # the oldest first; skip the unreachable
        oldest_time = now
        for i in range(width):
            for j in range(height):
                if blocking[i, j] and seen_at[i, j] < oldest_time:
                    oldest_time = seen_at[i, j]
        if oldest_time == now:
            break
        oldest = blocking & (seen_at == oldest_time)
        action = approach(passable, oldest, x, y, d)
        if action >= 0:
            return action
        blocking &= ~oldest
    return 0  # LEFT: turn and look


_NO_SEEN = np.zeros((1, 1), dtype=np.int64)


def _explore(passable: np.ndarray, memory: np.ndarray, seen_at: np.ndarray | None,
             x: int, y: int, d: int) -> int:
    if seen_at is None:
        return int(_explore_kernel(passable, memory, _NO_SEEN, False, x, y, d))
    return int(_explore_kernel(passable, memory, seen_at, True, x, y, d))


def skill_action(
    option: Option, memory: np.ndarray, pos: tuple[int, int], direction: int, occupied: np.ndarray,
    seen_at: np.ndarray | None = None,
) -> int:
    """The primitive action of ``option`` for an agent at ``pos`` facing ``direction`` whose
    remembered map is ``memory`` (width x height x 3); ``occupied`` marks cells holding agents;
    ``seen_at`` (width x height), when given, the step each cell was last in view."""
    return skill_actions([option], memory, pos, direction, occupied, seen_at)[0]


_DONE = {GO_TO: NOOP, PICK_UP: PICKUP, OPEN_VERB: TOGGLE}


def skill_actions(
    options: list[Option], memory: np.ndarray, pos: tuple[int, int], direction: int,
    occupied: np.ndarray | Callable[[], np.ndarray], seen_at: np.ndarray | None = None,
) -> list[int]:
    """:func:`skill_action` of several options at once (the teacher needs every admissible one):
    the walkable map is built once, and options on the same object (go to / pick up / open X) share
    one search. ``occupied`` may be a function, called only if an option needs it (drop)."""
    x, y = int(pos[0]), int(pos[1])
    d = int(direction)
    passable = None
    approached: dict[object, int] = {}
    explore: int | None = None
    out = []
    for option in options:
        verb = option.verb
        if verb == WAIT:
            out.append(NOOP)
            continue
        if passable is None:
            passable = walkable(memory)
            passable[x, y] = True
        if verb != EXPLORE:
            key = DROP if verb == DROP else option.target
            action = approached.get(key)
            if action is None:
                if verb == DROP:
                    targets = drop_cells(memory, occupied() if callable(occupied) else occupied)
                    targets[x, y] = False
                else:
                    t, c = option.target  # type: ignore[misc]
                    targets = object_cells(memory, t, c)
                action = approached[key] = int(approach(passable, targets, x, y, d))
            if action == ARRIVED:
                out.append(DROP_ACTION if verb == DROP else _DONE[verb])
                continue
            if action != UNREACHABLE:
                out.append(action)
                continue
        if explore is None:
            explore = _explore(passable, memory, seen_at, x, y, d)
        out.append(explore)
    return out


def skill_done(option: Option, before: tuple | None, after: tuple | None, action: int) -> bool:
    """Whether an option has run its course after one step: go to once it arrived (chose the
    no-op), pick up / drop once the held object changed, open once it toggled, wait after one step.
    ``before`` / ``after``: what the agent held before and after the step."""
    verb = option.verb
    if verb in (PICK_UP, DROP):
        return before != after
    if verb == OPEN_VERB:
        return action == TOGGLE
    if verb in (GO_TO, WAIT):
        return action == NOOP
    return False  # explore runs until the behaviour policy's time limit
