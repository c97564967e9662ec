"""Each agent's memory of the cells it has seen, in world coordinates.

LLM4Teach keeps the cells an agent has seen; so do we, for every agent of a world. The memory is a
``(agents, width, height, 3)`` uint8 array of (type, colour, state) per cell, ``unseen`` (0) where the
agent never looked. It is what the text c(s) describes and what the scripted skills plan over.

Rules: a cell is overwritten whenever it is in view; the agent's own cell is never read from its
view (multigrid writes the carried object there); a cell showing another agent keeps what was
remembered under it if one can stand there (floor, goal, lava, an open door), else it becomes empty
floor, or an open door (what was remembered is stale: a ball someone moved, a door opened).
"""

from __future__ import annotations

import numba as nb
import numpy as np
from multigrid.core.constants import State, Type

UNSEEN = Type.unseen.to_index()
EMPTY = Type.empty.to_index()
WALL = Type.wall.to_index()
FLOOR = Type.floor.to_index()
DOOR = Type.door.to_index()
KEY = Type.key.to_index()
BALL = Type.ball.to_index()
BOX = Type.box.to_index()
GOAL = Type.goal.to_index()
LAVA = Type.lava.to_index()
AGENT = Type.agent.to_index()
OPEN_STATE = State.open.to_index()

#: Unit vectors of multigrid's directions: right, down, left, up.
DIR_VEC = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=np.int64)


@nb.njit(cache=True)
def _update(memory, seen_at, now, images, pos, dirs, changed, visible):  # pragma: no cover - compiled
    n, width, height = memory.shape[0], memory.shape[1], memory.shape[2]
    v = images.shape[1]
    half = v // 2
    for a in range(n):
        fx, fy = DIR_VEC[dirs[a], 0], DIR_VEC[dirs[a], 1]
        rx, ry = -fy, fx
        px, py = pos[a, 0], pos[a, 1]
        objects_changed = False
        for b in range(n):
            visible[a, b] = False
        for i in range(v):
            for j in range(v):
                t = images[a, i, j, 0]
                if t == UNSEEN or (i == half and j == v - 1):
                    continue
                f, r = v - 1 - j, i - half
                wx, wy = px + f * fx + r * rx, py + f * fy + r * ry
                if wx < 0 or wy < 0 or wx >= width or wy >= height:
                    continue
                seen_at[a, wx, wy] = now
                if t == AGENT:
                    other = images[a, i, j, 1]
                    if other < n:
                        visible[a, other] = True
                    under = memory[a, wx, wy, 0]
                    # an agent stands only where one can walk: anything else remembered there is stale
                    if under == DOOR:
                        if memory[a, wx, wy, 2] != OPEN_STATE:
                            memory[a, wx, wy, 2] = OPEN_STATE
                            objects_changed = True
                    elif not (under == FLOOR or under == GOAL or under == LAVA):
                        if under >= DOOR:
                            objects_changed = True
                        memory[a, wx, wy, 0] = EMPTY
                        memory[a, wx, wy, 1] = 0
                        memory[a, wx, wy, 2] = 0
                    continue
                c, s = images[a, i, j, 1], images[a, i, j, 2]
                old_t = memory[a, wx, wy, 0]
                if old_t != t or memory[a, wx, wy, 1] != c or memory[a, wx, wy, 2] != s:
                    if old_t >= DOOR or t >= DOOR:  # an object appeared, vanished or changed
                        objects_changed = True
                    memory[a, wx, wy, 0] = t
                    memory[a, wx, wy, 1] = c
                    memory[a, wx, wy, 2] = s
        changed[a] = objects_changed


class AgentMemory:
    """The remembered maps of all agents of one world; call :meth:`reset` then :meth:`update`."""

    def __init__(self, num_agents: int, width: int, height: int) -> None:
        self.maps = np.zeros((num_agents, width, height, 3), dtype=np.uint8)
        #: step at which each agent last had each cell in view (-1: never)
        self.seen_at = np.full((num_agents, width, height), -1, dtype=np.int64)
        self.clock = 0
        self.objects_changed = np.ones(num_agents, dtype=np.bool_)
        self.visible = np.zeros((num_agents, num_agents), dtype=np.bool_)

    def reset(self, images: np.ndarray, pos: np.ndarray, dirs: np.ndarray) -> None:
        self.maps[...] = UNSEEN
        self.seen_at[...] = -1
        self.clock = -1
        agents = np.arange(len(pos))
        self.maps[agents, pos[:, 0], pos[:, 1], 0] = EMPTY  # agents start on the floor
        self.update(images, pos, dirs)
        self.seen_at[agents, pos[:, 0], pos[:, 1]] = self.clock
        self.objects_changed[:] = True

    def update(self, images: np.ndarray, pos: np.ndarray, dirs: np.ndarray) -> None:
        """Write the current views (``images``: agents x view x view x 3) into the maps.

        Afterwards ``objects_changed[a]`` tells whether agent ``a``'s remembered objects (doors,
        keys, balls, boxes, goals, lava) changed, and ``visible[a, b]`` whether ``a`` sees ``b``."""
        self.clock += 1
        _update(self.maps, self.seen_at, self.clock, images, pos, dirs, self.objects_changed, self.visible)


def seen_objects(memory: np.ndarray) -> tuple[tuple[int, int, int], ...]:
    """The (type, colour, state) of every object cell in one agent's map, in canonical order."""
    types = memory[..., 0]
    xs, ys = np.nonzero((types >= DOOR) & (types != AGENT))
    cells = memory[xs, ys]
    return tuple(sorted(map(tuple, cells.tolist())))
