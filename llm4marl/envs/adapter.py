"""A PettingZoo ``ParallelEnv`` over a multigrid world.

Replaces multigrid's own ``multigrid.pettingzoo`` wrapper, which breaks under gymnasium >= 1.0, reads
``agents`` before reset, has no ``state()`` and returns empty infos. This one passes
``pettingzoo.test.parallel_api_test`` and ``parallel_seed_test``:

- agents are strings ``agent_0 .. agent_{n-1}`` (the text the LLM reads numbers them from 1);
- observations are ``{"image": uint8 (view, view, 3), "direction": int}`` per agent, where the image
  holds (type, colour, state) per cell and the agent sits at (view // 2, view - 1) facing up;
- ``state()`` is the global state for a centralised critic (see :meth:`GridParallelEnv.state`);
- infos carry ``{"success": bool}`` per agent;
- ``visits`` counts, per agent, the steps of this episode it has stood on each cell facing each way
  (what an agent can keep by itself: where it is, by adding up its own moves), and
  :meth:`GridParallelEnv.revisits` reads it for the cell and facing each agent is at now;
- an episode ends from the terminations / truncations the world reports, never from its agent list,
  and a step may omit finished agents (the world still gets an action for each: ``done``, a no-op).
"""

from __future__ import annotations

import functools
from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from multigrid.base import MultiGridEnv
from multigrid.core.actions import Action
from multigrid.core.agent import AgentState
from pettingzoo import ParallelEnv

NOOP = int(Action.done)
#: Per agent in ``state()``: direction, x, y, terminated, carried (type, colour, state).
AGENT_STATE_FEATURES = AgentState.dim - AgentState.DIR


class GridParallelEnv(ParallelEnv):
    """PettingZoo view of a :class:`multigrid.base.MultiGridEnv` (see module doc)."""

    metadata: ClassVar[dict[str, Any]] = {
        "render_modes": ["rgb_array"], "is_parallelizable": True, "name": "llm4marl_grid"}

    def __init__(self, world: MultiGridEnv, env_id: str, seed: int | None = None) -> None:
        self.world = world
        self.env_id = env_id
        self.metadata = {**self.metadata, "name": env_id}
        self.render_mode = world.render_mode
        self.possible_agents = [f"agent_{i}" for i in range(world.num_agents)]
        self.agent_index = {name: i for i, name in enumerate(self.possible_agents)}
        self.agents: list[str] = []
        self.view_size = world.agents[0].view_size
        self.state_space = spaces.Box(0, 255, (self.state_size,), dtype=np.uint8)
        self._first_seed = seed
        self._noop_actions = dict.fromkeys(range(world.num_agents), NOOP)
        self.visits = np.zeros((world.num_agents, world.width, world.height, 4), np.int32)

    # -- spaces ----------------------------------------------------------------------------------
    @functools.cache  # noqa: B019 - one space object per agent, as PettingZoo asks
    def observation_space(self, agent: str) -> spaces.Space:
        v = self.view_size
        return spaces.Dict({
            "image": spaces.Box(0, 255, (v, v, 3), dtype=np.uint8),
            "direction": spaces.Discrete(4),
        })

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> spaces.Space:
        return spaces.Discrete(len(Action))

    @property
    def state_size(self) -> int:
        return self.world.width * self.world.height * 3 + self.world.num_agents * AGENT_STATE_FEATURES

    # -- dynamics --------------------------------------------------------------------------------
    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, dict], dict[str, dict]]:
        if seed is None and self._first_seed is not None:
            seed, self._first_seed = self._first_seed, None
        obs, _ = self.world.reset(seed=seed)
        self.agents = self.possible_agents[:]
        self.visits[:] = 0
        self._count_visits()
        return self._observations(obs, self.agents), {a: {"success": False} for a in self.agents}

    def step(self, actions: dict[str, int]):  # type: ignore[override]
        world_actions = dict(self._noop_actions)
        for name, action in actions.items():
            world_actions[self.agent_index[name]] = int(action)
        obs, rew, term, trunc, _ = self.world.step(world_actions)
        self._count_visits()
        live = self.agents
        index = self.agent_index
        success = bool(self.world.success)
        rewards = {a: float(rew[index[a]]) for a in live}
        terminations = {a: bool(term[index[a]]) for a in live}
        truncations = {a: bool(trunc[index[a]]) for a in live}
        infos = {a: {"success": success} for a in live}
        observations = self._observations(obs, live)
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        return observations, rewards, terminations, truncations, infos

    def _count_visits(self) -> None:
        pos, facing = self._here()
        np.add.at(self.visits, (np.arange(len(pos)), pos[:, 0], pos[:, 1], facing), 1)

    def _here(self) -> tuple[np.ndarray, np.ndarray]:
        states = self.world.agent_states
        return np.asarray(states.pos), np.asarray(states.dir) % 4

    def revisits(self) -> np.ndarray:
        """[agents] int: how many earlier steps of this episode each agent stood where it stands now,
        facing the way it faces now (0 the first time)."""
        pos, facing = self._here()
        return self.visits[np.arange(len(pos)), pos[:, 0], pos[:, 1], facing] - 1

    def _observations(self, obs: dict[int, dict], names: list[str]) -> dict[str, dict]:
        index = self.agent_index
        return {
            a: {"image": obs[index[a]]["image"].astype(np.uint8),
                "direction": int(obs[index[a]]["direction"])}
            for a in names
        }

    def state(self) -> np.ndarray:
        """Global state, uint8: the full grid encoding (width, height, 3) flattened, then per agent
        direction, x, y, terminated and the carried object's (type, colour, state)."""
        grid = self.world.grid.state.reshape(-1)
        agents = np.asarray(self.world.agent_states)[:, AgentState.DIR:].reshape(-1)
        return np.concatenate([grid, agents]).astype(np.uint8)

    def render(self) -> np.ndarray | None:
        return self.world.get_frame(highlight=True) if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        self.world.close()

    def __repr__(self) -> str:
        return f"GridParallelEnv({self.env_id}, agents={len(self.possible_agents)})"
