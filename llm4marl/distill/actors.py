"""What the shared actor sees, and the network that reads it: ``--actor view | gru | map``.

- ``view`` (MAPPO's): the agent's local view (one-hot cells), its direction and its agent id,
  through an MLP. Memoryless: two places that look alike are the same to it.
- ``gru`` (rMAPPO's): the same input, an MLP base, then a GRU whose hidden state carries what the
  agent saw and did earlier in the episode (zeroed at each episode's start); trained on chunks of
  consecutive steps replayed from the hidden state stored at each chunk's start.
- ``gru-visits``: ``gru``'s input plus how often the agent has stood on its cell facing its way
  earlier in the episode (0, 1, 2, 3 or more, one-hot; the env's ``revisits``). A greedy recurrent
  policy can fall into a cycle (turning on the spot, or round a few cells) until the episode times
  out; the count changes every lap, so the same place and view stop looking the same.
- ``gru-visits-log``: ``gru-visits``' input plus the same count uncapped on a log scale
  (log2(1 + count) / 8, at most 1), so it still changes after the third lap, where the one-hot stops.
- ``map``: the agent's own remembered map in world coordinates -- what
  :class:`~llm4marl.envs.memory.AgentMemory` holds, the map c(s) is rendered from and the skills plan
  over -- as one-hot cell channels, plus a channel each for where the agent is, where it faces, the
  cells in view now and the other agents in view now; what it holds, its direction and its agent id
  as a vector. A small CNN (LLM4Teach's student: 3 conv layers) reads the map, an MLP the rest.
  Other agents are not in the map (they move).

An actor input turns what one env shows (its observations, and with ``needs_memory`` the
:class:`~llm4marl.pipeline.situation.SituationTracker` that follows it) into a fixed-size float
vector per agent, so rollout buffers stay flat whatever the actor; the network reshapes it.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from llm4marl.distill.networks import CELL, N_ACTIONS, N_COLOURS, N_TYPES, NormFirst, _layer, encode_cells, mlp
from llm4marl.envs.adapter import GridParallelEnv
from llm4marl.errors import UserError
from llm4marl.pipeline.situation import SituationTracker

ACTORS = ("view", "gru", "gru-visits", "gru-visits-log", "map")
_EYE4 = np.eye(4, dtype=np.float32)


class ActorInput(Protocol):
    needs_memory: bool
    dim: int

    def raw(self, env: GridParallelEnv, obs: dict, tracker: SituationTracker | None) -> tuple[np.ndarray, ...]:
        """What the env shows each of its agents now (an absent agent: zeros), as small arrays."""
        ...

    def encode(self, raws: list[tuple[np.ndarray, ...]]) -> np.ndarray:
        """The raw arrays of several envs -> [envs x agents, dim] float32."""
        ...

    def network(self, hidden: int) -> nn.Module: ...


def _views(env: GridParallelEnv, obs: dict) -> tuple[np.ndarray, np.ndarray]:
    n, v = env.world.num_agents, env.view_size
    images = np.zeros((n, v, v, 3), np.uint8)
    dirs = np.zeros(n, np.int64)
    for name, ob in obs.items():
        a = env.agent_index[name]
        images[a], dirs[a] = ob["image"], ob["direction"]
    return images, dirs


class ViewInput:
    """The local view, direction and agent id (MAPPO's actor input)."""

    needs_memory = False

    def __init__(self, env: GridParallelEnv) -> None:
        self.n_agents, self.view = env.world.num_agents, env.view_size
        self.dim = self.view * self.view * CELL + 4 + self.n_agents

    def raw(self, env: GridParallelEnv, obs: dict, tracker: SituationTracker | None) -> tuple[np.ndarray, ...]:
        return _views(env, obs)

    def encode(self, raws: list[tuple[np.ndarray, ...]]) -> np.ndarray:
        images = np.concatenate([r[0] for r in raws])
        dirs = np.concatenate([r[1] for r in raws])
        agents = np.tile(np.arange(self.n_agents), len(raws))
        b = len(images)
        return np.concatenate([encode_cells(images).reshape(b, -1), _EYE4[dirs % 4],
                               np.eye(self.n_agents, dtype=np.float32)[agents]], axis=1)

    def network(self, hidden: int) -> nn.Module:
        return MLPActor(self.dim, hidden)


class RecurrentViewInput(ViewInput):
    def network(self, hidden: int) -> nn.Module:
        return GRUActor(self.dim, hidden)


#: Earlier visits of the agent's (cell, facing) this episode as a one-hot: 0, 1, 2, 3 or more.
REVISITS = 4


class RevisitsInput(RecurrentViewInput):
    """The ``gru`` input plus the agent's earlier visits of where it stands now, facing the way it faces."""

    def __init__(self, env: GridParallelEnv) -> None:
        super().__init__(env)
        self.dim += REVISITS

    def raw(self, env: GridParallelEnv, obs: dict, tracker: SituationTracker | None) -> tuple[np.ndarray, ...]:
        return (*_views(env, obs), np.minimum(env.revisits(), REVISITS - 1))

    def encode(self, raws: list[tuple[np.ndarray, ...]]) -> np.ndarray:
        revisits = np.concatenate([r[2] for r in raws])
        return np.concatenate([super().encode(raws), np.eye(REVISITS, dtype=np.float32)[revisits]], axis=1)


#: The uncapped count's scale: log2(1 + count) / LOG_VISITS, at most 1 (255 earlier visits or more).
LOG_VISITS = 8.0


class LogRevisitsInput(RevisitsInput):
    """The ``gru-visits`` input plus log2(1 + earlier visits) / 8 (capped at 1): a greedy policy that
    cycles through the same cells sees this grow on every lap, where the one-hot stops at 3."""

    def __init__(self, env: GridParallelEnv) -> None:
        super().__init__(env)
        self.dim += 1

    def raw(self, env: GridParallelEnv, obs: dict, tracker: SituationTracker | None) -> tuple[np.ndarray, ...]:
        counts = env.revisits()
        return (*_views(env, obs), np.minimum(counts, REVISITS - 1), counts)

    def encode(self, raws: list[tuple[np.ndarray, ...]]) -> np.ndarray:
        counts = np.concatenate([r[3] for r in raws]).astype(np.float32)
        scaled = np.minimum(np.log2(1.0 + counts) / LOG_VISITS, 1.0)
        return np.concatenate([super().encode([r[:3] for r in raws]), scaled[:, None]], axis=1)


#: Map channels after the cell one-hot: the agent itself, in view now, another agent now, its facing (4).
_MAP_EXTRA = 1 + 1 + 1 + 4


class MapInput:
    """The agent's remembered map in world coordinates, where it is and faces, what it sees now."""

    needs_memory = True

    def __init__(self, env: GridParallelEnv) -> None:
        world = env.world
        self.n_agents, self.width, self.height = world.num_agents, world.width, world.height
        self.channels = CELL + _MAP_EXTRA
        self.vector = N_TYPES + N_COLOURS + 4 + self.n_agents
        self.dim = self.channels * self.width * self.height + self.vector

    def raw(self, env: GridParallelEnv, obs: dict, tracker: SituationTracker | None) -> tuple[np.ndarray, ...]:
        if tracker is None:
            raise ValueError("the map actor reads the agents' memory: it needs a SituationTracker")
        memory = tracker.memory
        n = self.n_agents
        pos, dirs = tracker.positions, tracker.directions
        marks = np.zeros((n, self.width, self.height, 3), np.uint8)  # me, in view now, another agent now
        agents = np.arange(n)
        marks[agents, pos[:, 0], pos[:, 1], 0] = 1
        marks[..., 1] = memory.seen_at == memory.clock
        for a in range(n):
            for b in np.flatnonzero(memory.visible[a]):
                if b != a:
                    marks[a, pos[b, 0], pos[b, 1], 2] = 1
        carry = np.zeros((n, 2), np.int64)
        for a, held in enumerate(tracker.carrying):
            if held is not None:
                carry[a] = held
        return memory.maps.copy(), marks, dirs.copy(), pos.copy(), carry

    def encode(self, raws: list[tuple[np.ndarray, ...]]) -> np.ndarray:
        maps = np.concatenate([r[0] for r in raws])
        marks = np.concatenate([r[1] for r in raws]).astype(np.float32)
        dirs = np.concatenate([r[2] for r in raws])
        pos = np.concatenate([r[3] for r in raws])
        carry = np.concatenate([r[4] for r in raws])
        b = len(maps)
        facing = np.zeros((b, self.width, self.height, 4), np.float32)
        facing[np.arange(b), pos[:, 0], pos[:, 1], dirs % 4] = 1.0
        grid = np.concatenate([encode_cells(maps), marks, facing], axis=-1)  # [b, W, H, channels]
        grid = grid.transpose(0, 3, 1, 2).reshape(b, -1)                     # channels first, flat
        agents = np.tile(np.arange(self.n_agents), len(raws))
        vec = np.concatenate([np.eye(N_TYPES, dtype=np.float32)[np.minimum(carry[:, 0], N_TYPES - 1)],
                              np.eye(N_COLOURS, dtype=np.float32)[np.minimum(carry[:, 1], N_COLOURS - 1)],
                              _EYE4[dirs % 4], np.eye(self.n_agents, dtype=np.float32)[agents]], axis=1)
        return np.concatenate([grid, vec], axis=1)

    def network(self, hidden: int) -> nn.Module:
        return MapActor(self.channels, self.width, self.height, self.vector, hidden)


class MLPActor(nn.Module):
    """Logits over the 7 primitive actions from a flat input (MAPPO's actor)."""

    def __init__(self, n_in: int, hidden: int = 64) -> None:
        super().__init__()
        self.net = mlp(n_in, hidden, N_ACTIONS, head_gain=0.01)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)

    def with_aux(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits, the auxiliary head's logits) from the same features (``--advisor``)."""
        features = self.net[:-1](x)
        return self.net[-1](features), self.aux(features)


class GRUActor(nn.Module):
    """rMAPPO's recurrent actor: MLP base, one GRU layer, LayerNorm, the action head. One GRU cell
    stepped in time serves both acting and training, so a replayed chunk gives exactly the
    probabilities the actions were sampled with."""

    recurrent = True

    def __init__(self, n_in: int, hidden: int = 64) -> None:
        super().__init__()
        self.hidden_size = hidden
        self.base = NormFirst(nn.LayerNorm(n_in), _layer(n_in, hidden), nn.ReLU(), nn.LayerNorm(hidden),
                              _layer(hidden, hidden), nn.ReLU())
        self.cell = nn.GRUCell(hidden, hidden)
        for name, param in self.cell.named_parameters():
            if "weight" in name:
                nn.init.orthogonal_(param)
            else:
                nn.init.zeros_(param)
        self.norm = nn.LayerNorm(hidden)
        self.head = _layer(hidden, N_ACTIONS, 0.01)

    def initial(self, n: int) -> torch.Tensor:
        return torch.zeros(n, self.hidden_size)

    def step(self, x: torch.Tensor, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step for N agents: (logits [N, 7], next hidden state [N, H])."""
        h = self.cell(self.base(x), h)
        return self.head(self.norm(h)), h

    def sequence(self, x: torch.Tensor, h: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        """x [L, N, D] from hidden state h [N, H]; ``starts[t]`` 1 where an episode begins at step t
        (its hidden state is zeroed first). Returns logits [L, N, 7]."""
        return self._unroll(x, h, starts, aux=False)[0]

    def sequence_with_aux(self, x: torch.Tensor, h: torch.Tensor, starts: torch.Tensor
                          ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`sequence` and the auxiliary head's logits from the same features (``--advisor``)."""
        return self._unroll(x, h, starts, aux=True)

    def _unroll(self, x: torch.Tensor, h: torch.Tensor, starts: torch.Tensor, aux: bool
                ) -> tuple[torch.Tensor, torch.Tensor | None]:
        z = self.base(x)
        out, out_aux = [], []
        for t in range(len(x)):
            h = self.cell(z[t], h * (1.0 - starts[t, :, None]))
            features = self.norm(h)
            out.append(self.head(features))
            if aux:
                out_aux.append(self.aux(features))
        return torch.stack(out), torch.stack(out_aux) if aux else None


class MapActor(nn.Module):
    """3 conv layers over the map (LLM4Teach's student: 16/32/64 there; 16/32/32 here, for CPU
    speed), flattened, joined with the vector part, then MAPPO's MLP head."""

    def __init__(self, channels: int, width: int, height: int, vector: int, hidden: int = 64) -> None:
        super().__init__()
        self.shape = (channels, width, height)
        self.split = channels * width * height
        self.conv = nn.Sequential(
            nn.Conv2d(channels, 16, 3, padding=1), nn.ReLU(), nn.Conv2d(16, 32, 3, padding=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, padding=1), nn.ReLU(), nn.Flatten())
        self.head = mlp(32 * width * height + vector, hidden, N_ACTIONS, head_gain=0.01)
        for m in self.conv:
            if isinstance(m, nn.Conv2d):
                nn.init.orthogonal_(m.weight, float(np.sqrt(2)))
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self._joined(x))

    def with_aux(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits, the auxiliary head's logits) from the same features (``--advisor``)."""
        features = self.head[:-1](self._joined(x))
        return self.head[-1](features), self.aux(features)

    def _joined(self, x: torch.Tensor) -> torch.Tensor:
        grid = x[:, : self.split].reshape(-1, *self.shape)
        return torch.cat([self.conv(grid), x[:, self.split:]], dim=1)


def default_actor(n_agents: int) -> str:
    """What ``--actor auto`` (the default) picks: ``gru-visits`` for one agent, where the ``gru``
    actor's greedy policy loops (LavaDoorKey: 0.87 greedy against 0.99 sampled; with the visits 0.94,
    the same AULC: docs/results.md, 2026-12-20), ``gru`` for more, where ``gru-visits`` recovered
    from a late collapse less often (LockedHallway-2Rooms: 2 seeds of 12 ended collapsed, 0 with ``gru``)."""
    return "gru-visits" if n_agents == 1 else "gru"


def actor_input(kind: str, env: GridParallelEnv) -> ActorInput:
    if kind == "view":
        return ViewInput(env)
    if kind == "gru":
        return RecurrentViewInput(env)
    if kind == "gru-visits":
        return RevisitsInput(env)
    if kind == "gru-visits-log":
        return LogRevisitsInput(env)
    if kind == "map":
        return MapInput(env)
    raise UserError(f"unknown --actor {kind!r}; choose {', '.join(ACTORS)}.")


def build_actor(kind: str, env: GridParallelEnv, hidden: int, aux: bool = False) -> tuple[ActorInput, nn.Module]:
    """The input encoder and the (untrained) network of actor ``kind`` for ``env``; with ``aux``,
    a second action head ``aux`` on the same features (ADVISOR's imitation-only head)."""
    inp = actor_input(kind, env)
    net = inp.network(hidden)
    if aux:
        net.aux = _layer(hidden, N_ACTIONS, 0.01)
    return inp, net


def observe(inp: ActorInput, envs: list[GridParallelEnv], obs: list[dict],
            trackers: list[SituationTracker] | list[Any]) -> np.ndarray:
    """The actor's input for every agent of every env: [envs x agents, dim]."""
    return inp.encode([inp.raw(env, ob, trackers[e] if inp.needs_memory else None)
                       for e, (env, ob) in enumerate(zip(envs, obs, strict=True))])
