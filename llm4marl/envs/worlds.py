"""The grid worlds: multigrid 0.1.0 tasks with their known bugs fixed, and LLM4Teach's DoorKey tasks.

Every class here is a ``multigrid.MultiGridEnv`` (a gymnasium env over a dict of agents); the
PettingZoo adapter in :mod:`llm4marl.envs.adapter` wraps them. The fixes (see NOTES.md):

1. ``reset(seed=s)`` did not reproduce layouts: multigrid's ``RandomMixin`` keeps the generator made in
   ``__init__`` while gymnasium's ``reset`` installs a new one. :class:`SeededMixin` re-points it at
   ``self.np_random`` right before the layout is generated.
2. RedBlueDoors: two agents toggling the blue door in one step open and re-close it, and the success
   check (which looks at the door after all actions) misses it; its failure branch also closed the
   door without updating the grid encoding. :class:`RedBlueDoors` watches the blue door's toggle.
3. LockedHallway reports ``terminations`` without marking agents terminated; the adapter ends episodes
   from the terminations dict, and :class:`LockedHallway` records success when all doors are unlocked.

Each env sets ``self.success`` when its task is solved, so callers never re-derive it from rewards.
"""

from __future__ import annotations

import os
from typing import Any

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # multigrid imports pygame at import time

from multigrid.base import MultiGridEnv
from multigrid.core.actions import Action
from multigrid.core.constants import Type
from multigrid.core.grid import Grid
from multigrid.core.mission import MissionSpace
from multigrid.core.world_object import Door, Key, Lava
from multigrid.envs import BlockedUnlockPickupEnv, LockedHallwayEnv, RedBlueDoorsEnv


class SeededMixin:
    """Fixes multigrid's seeding and records task success in ``self.success``."""

    success: bool = False

    def _gen_grid(self, width: int, height: int) -> None:
        # RandomMixin stores its generator under a name-mangled attribute; point it at the generator
        # gymnasium's reset(seed=...) has just installed, so the layout follows the seed.
        self._RandomMixin__np_random = self.np_random  # type: ignore[attr-defined]
        self.success = False
        super()._gen_grid(width, height)  # type: ignore[misc]

    def on_success(self, agent, rewards, terminations) -> None:  # type: ignore[no-untyped-def]
        self.success = True
        super().on_success(agent, rewards, terminations)  # type: ignore[misc]


class RedBlueDoors(SeededMixin, RedBlueDoorsEnv):
    """Open the red door, then the blue one; blue first fails. Toggle race fixed (see module doc)."""

    def _gen_grid(self, width: int, height: int) -> None:
        super()._gen_grid(width, height)
        for pos, obj in self.grid.world_objects.items():  # multigrid sets the doors without cur_pos
            if obj is self.red_door or obj is self.blue_door:
                obj.init_pos = obj.cur_pos = pos
        self._blue_opened: tuple[int, bool] | None = None
        door = self.blue_door
        base_toggle = door.toggle

        def watched_toggle(env, agent, pos):  # type: ignore[no-untyped-def]
            was_open = door.is_open
            changed = base_toggle(env, agent, pos)
            if not was_open and door.is_open and self._blue_opened is None:
                # Remember who opened it and whether red was open at that moment.
                self._blue_opened = (agent.index, bool(self.red_door.is_open))
            return changed

        door.toggle = watched_toggle  # an instance attribute shadows the class method

    def step(self, actions):  # type: ignore[no-untyped-def]
        self._blue_opened = None
        obs, reward, terminated, truncated, info = MultiGridEnv.step(self, actions)
        if self._blue_opened is not None:
            index, red_was_open = self._blue_opened
            agent = self.agents[index]
            if red_was_open:
                self.on_success(agent, reward, terminated)
            else:
                self.on_failure(agent, reward, terminated)
                self.blue_door.is_open = False
                self.grid.update(*self.blue_door.cur_pos)
        return obs, reward, terminated, truncated, info


class LockedHallway(SeededMixin, LockedHallwayEnv):
    """Unlock every room off a hallway; keys may lie in other locked rooms."""

    def step(self, actions):  # type: ignore[no-untyped-def]
        obs, reward, terminated, truncated, info = super().step(actions)
        if len(self.unlocked_doors) == len(self.rooms):
            self.success = True
        return obs, reward, terminated, truncated, info


class BlockedUnlockPickup(SeededMixin, BlockedUnlockPickupEnv):
    """Move the ball that blocks a locked door, unlock it, pick up the box behind it."""


class _DoorKeyWorld(MultiGridEnv):
    """LLM4Teach's SimpleDoorKey (``lava=False``) and LavaDoorKey (``lava=True``) on multigrid.

    A room whose sides are drawn uniformly from [``min_room``, ``max_room``] sits at a random place on
    a ``size`` x ``size`` canvas, with one locked door on a random wall, its key inside, and the
    agents at random poses inside. Opening the door pays ``1 - 0.9 t / max_steps`` and ends the
    episode. With ``lava``, one lava tile inside the room (never in front of the door, never cutting
    the key or the door off) ends the episode with 0 when stepped on. Defaults follow LLM4Teach:
    view size 3, ``max_steps`` 150.
    """

    def __init__(
        self,
        lava: bool = False,
        size: int = 10,
        min_room: int = 5,
        max_room: int = 10,
        max_steps: int = 150,
        agents: int = 1,
        agent_view_size: int = 3,
        joint_reward: bool = True,
        **kwargs: Any,
    ) -> None:
        if not 5 <= min_room <= max_room <= size:
            raise ValueError(f"need 5 <= min_room <= max_room <= size, got {min_room}, {max_room}, {size}")
        self.lava = lava
        self.min_room, self.max_room = min_room, max_room
        mission = "open the door" + (" and avoid the lava" if lava else "")
        super().__init__(
            mission_space=MissionSpace.from_string(mission),
            agents=agents,
            grid_size=size,
            max_steps=max_steps,
            agent_view_size=agent_view_size,
            joint_reward=joint_reward,
            success_termination_mode="any",
            failure_termination_mode="any",
            **kwargs,
        )

    def _gen_grid(self, width: int, height: int) -> None:
        for _ in range(100):
            if self._try_layout(width, height):
                return
        raise RuntimeError("DoorKey: no solvable layout in 100 draws")  # pragma: no cover

    def _try_layout(self, width: int, height: int) -> bool:
        w = self._rand_int(self.min_room, self.max_room + 1)
        h = self._rand_int(self.min_room, self.max_room + 1)
        x0 = self._rand_int(0, width - w + 1)
        y0 = self._rand_int(0, height - h + 1)
        self.grid = Grid(width, height)
        self.grid.wall_rect(x0, y0, w, h)
        # Door on a random wall, never at a corner; `inside` is the cell in front of it.
        side = self._rand_int(0, 4)
        if side in (0, 2):  # top / bottom wall
            dx = self._rand_int(x0 + 1, x0 + w - 1)
            door_pos = (dx, y0 if side == 0 else y0 + h - 1)
            inside = (dx, door_pos[1] + (1 if side == 0 else -1))
        else:  # left / right wall
            dy = self._rand_int(y0 + 1, y0 + h - 1)
            door_pos = (x0 if side == 3 else x0 + w - 1, dy)
            inside = (door_pos[0] + (1 if side == 3 else -1), dy)
        colour = self._rand_color()
        self.door = Door(colour, is_locked=True)
        self.put_obj(self.door, *door_pos)
        top, room = (x0 + 1, y0 + 1), (w - 2, h - 2)
        self.key = Key(colour)
        self.place_obj(self.key, top=top, size=room)
        for agent in self.agents:
            self.place_agent(agent, top=top, size=room)
        if self.lava:
            lava_pos = self.place_obj(Lava(), top=top, size=room,
                                      reject_fn=lambda _env, pos: tuple(pos) == inside)
            if not self._solvable(inside, lava_pos):
                return False
        return True

    def _solvable(self, inside: tuple[int, int], lava_pos: tuple[int, int]) -> bool:
        """Every agent reaches the key's neighbourhood and the door's front cell without lava."""
        blocked = self.grid.state[..., 0] != Type.empty.to_index()  # only empty cells are walked
        blocked[lava_pos] = True
        start = tuple(self.agents[0].state.pos)
        seen, frontier = {start}, [start]
        while frontier:
            x, y = frontier.pop()
            for nx, ny in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
                if (nx, ny) not in seen and not blocked[nx, ny]:
                    seen.add((nx, ny))
                    frontier.append((nx, ny))
        kx, ky = self.key.cur_pos
        key_reachable = any(p in seen for p in ((kx + 1, ky), (kx - 1, ky), (kx, ky + 1), (kx, ky - 1)))
        agents_together = all(tuple(a.state.pos) in seen for a in self.agents)
        return key_reachable and inside in seen and agents_together

    def step(self, actions):  # type: ignore[no-untyped-def]
        obs, reward, terminated, truncated, info = super().step(actions)
        if self.door.is_open and not self.success:
            opener = next(
                (a for i, a in enumerate(self.agents)
                 if actions.get(i) == Action.toggle and tuple(a.front_pos) == tuple(self.door.cur_pos)),
                self.agents[0],
            )
            self.on_success(opener, reward, terminated)
        return obs, reward, terminated, truncated, info


class DoorKey(SeededMixin, _DoorKeyWorld):
    __doc__ = _DoorKeyWorld.__doc__


__all__ = ["BlockedUnlockPickup", "DoorKey", "LockedHallway", "RedBlueDoors"]
