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


def skill_action(
    option: Option, memory: np.ndarray, pos: tuple[int, int], direction: int, positions: np.ndarray,
    seen_at: np.ndarray | None = None,
) -> int:
    """The primitive action of ``option`` for an agent at ``pos`` facing ``direction`` whose
    remembered map is ``memory`` (width x height x 3); ``positions`` [n_agents, 2] are where the
    agents stand; ``seen_at`` (width x height), when given, the step each cell was last in view."""
    return skill_actions([option], memory, pos, direction, positions, seen_at)[0]


_VERB_CODE = {EXPLORE: 0, GO_TO: 1, PICK_UP: 2, OPEN_VERB: 3, DROP: 4, WAIT: 5}
_C_EXPLORE, _C_GO_TO, _C_PICK_UP, _C_OPEN, _C_DROP, _C_WAIT = range(6)


def option_codes(options: list[Option] | tuple[Option, ...]) -> np.ndarray:
    """[n, 3] int64 (verb code, target type, target colour) for :func:`skill_actions_kernel`."""
    out = np.zeros((len(options), 3), dtype=np.int64)
    for i, o in enumerate(options):
        out[i, 0] = _VERB_CODE[o.verb]
        if o.target is not None:
            out[i, 1], out[i, 2] = o.target
    return out


@nb.njit(cache=True)
def skill_actions_kernel(codes, memory, x, y, d, positions, seen_at, use_seen):  # pragma: no cover - compiled
    """The action of every option in ``codes`` (see :func:`option_codes`) for the agent at (x, y)
    facing ``d``; ``positions`` [n_agents, 2] mark the cells holding agents (drop avoids them).
    Options on the same object share one search; the walkable map and explore are computed once."""
    n = codes.shape[0]
    out = np.empty(n, dtype=np.int64)
    searched = np.full(n, -3, dtype=np.int64)  # per option: its search's result, -3 = not searched
    passable = np.zeros((1, 1), dtype=np.bool_)
    have_passable = False
    explore = -1
    for i in range(n):
        verb = codes[i, 0]
        if verb == _C_WAIT:
            out[i] = NOOP
            continue
        if not have_passable:
            passable = walkable(memory)
            passable[x, y] = True
            have_passable = True
        if verb != _C_EXPLORE:
            action = -3
            for j in range(i):  # go to / pick up / open X share X's search; drops share theirs
                if searched[j] != -3 and ((verb == _C_DROP and codes[j, 0] == _C_DROP) or (
                        verb != _C_DROP and codes[j, 0] != _C_DROP and codes[j, 1] == codes[i, 1]
                        and codes[j, 2] == codes[i, 2])):
                    action = searched[j]
                    break
            if action == -3:
                if verb == _C_DROP:
                    occupied = np.zeros((memory.shape[0], memory.shape[1]), dtype=np.bool_)
                    for k in range(positions.shape[0]):
                        occupied[positions[k, 0], positions[k, 1]] = True
                    targets = drop_cells(memory, occupied)
                    targets[x, y] = False
                else:
                    targets = object_cells(memory, codes[i, 1], codes[i, 2])
                action = approach(passable, targets, x, y, d)
            searched[i] = action
            if action == ARRIVED:
                if verb == _C_DROP:
                    out[i] = DROP_ACTION
                elif verb == _C_GO_TO:
                    out[i] = NOOP
                elif verb == _C_PICK_UP:
                    out[i] = PICKUP
                else:
                    out[i] = TOGGLE
                continue
            if action != UNREACHABLE:
                out[i] = action
                continue
        if explore < 0:
            explore = _explore_kernel(passable, memory, seen_at, use_seen, x, y, d)
        out[i] = explore
    return out


@nb.njit(cache=True)
def skill_mixture(codes, weights, maps, seen_at, positions, directions, a):  # pragma: no cover - compiled
    """sum_k weights[k] * onehot(action of option k) for agent ``a``, normalised: the teacher's pi_T in
    one call (``maps``, ``seen_at``: every agent's memory; few arguments, as each costs dispatch time)."""
    actions = skill_actions_kernel(codes, maps[a], positions[a, 0], positions[a, 1], directions[a], positions,
                                   seen_at[a], True)
    out = np.zeros(7, dtype=np.float64)
    for k in range(actions.shape[0]):
        out[actions[k]] += weights[k]
    return (out / out.sum()).astype(np.float32)


def skill_actions(
    options: list[Option], memory: np.ndarray, pos: tuple[int, int], direction: int,
    positions: np.ndarray, seen_at: np.ndarray | None = None, codes: np.ndarray | None = None,
) -> list[int]:
    """:func:`skill_action` of several options at once (the teacher needs every admissible one),
    in one compiled call. ``positions`` [n_agents, 2]: where the agents stand; ``codes``: the
    options' :func:`option_codes`, when the caller has them cached."""
    codes = option_codes(options) if codes is None else codes
    seen = _NO_SEEN if seen_at is None else seen_at
    return skill_actions_kernel(codes, memory, int(pos[0]), int(pos[1]), int(direction),
                                np.asarray(positions, dtype=np.int64).reshape(-1, 2), seen,
                                seen_at is not None).tolist()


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
