"""The centralised critic and its input, and the pieces every network shares.

Cells are one-hot encoded (type, colour, state); the critic sees the env's global ``state()`` and
the agent id (the actors are in :mod:`llm4marl.distill.actors`). Defaults follow the MAPPO
reference implementation (marlbenchmark/on-policy): hidden 64, LayerNorm, orthogonal init,
policy-head gain 0.01.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from llm4marl.envs.adapter import AGENT_STATE_FEATURES, GridParallelEnv

N_TYPES, N_COLOURS, N_STATES = 11, 6, 4  # multigrid types; colours; door states 0-2, agent directions 0-3
CELL = N_TYPES + N_COLOURS + N_STATES
N_ACTIONS = 7
_EYE = {k: np.eye(k, dtype=np.float32) for k in (N_TYPES, N_COLOURS, N_STATES, 4)}


#: Every (type, colour, state) one-hot, row type * 24 + colour * 4 + state: one lookup per cell.
_CELLS = np.concatenate([np.repeat(_EYE[N_TYPES], N_COLOURS * N_STATES, axis=0),
                         np.tile(np.repeat(_EYE[N_COLOURS], N_STATES, axis=0), (N_TYPES, 1)),
                         np.tile(_EYE[N_STATES], (N_TYPES * N_COLOURS, 1))], axis=1)


def encode_cells(cells: np.ndarray) -> np.ndarray:
    """[..., 3] uint8 (type, colour, state) -> [..., CELL] float32 one-hot."""
    t = np.minimum(cells[..., 0], N_TYPES - 1).astype(np.intp)
    c = np.minimum(cells[..., 1], N_COLOURS - 1)
    s = np.minimum(cells[..., 2], N_STATES - 1)
    return _CELLS[(t * N_COLOURS + c) * N_STATES + s]


class CriticInput:
    """Turns one env's global state into the critic's input."""

    def __init__(self, env: GridParallelEnv) -> None:
        world = env.world
        self.n_agents = world.num_agents
        self.width, self.height = world.width, world.height
        self.dim = self.width * self.height * CELL + self.n_agents * (4 + 3 + N_TYPES + N_COLOURS) + self.n_agents

    def encode(self, states: np.ndarray, agents: np.ndarray) -> np.ndarray:
        """states [B, state_size] uint8 -> [B, critic_dim]."""
        b = len(states)
        cells = self.width * self.height * 3
        grid = encode_cells(states[:, :cells].reshape(b, -1, 3)).reshape(b, -1)
        per = states[:, cells:].reshape(b, self.n_agents, AGENT_STATE_FEATURES).astype(np.int64)
        direction, x, y, term = per[..., 0], per[..., 1], per[..., 2], per[..., 3]
        feats = np.concatenate([
            _EYE[4][direction % 4], (x / self.width)[..., None].astype(np.float32),
            (y / self.height)[..., None].astype(np.float32), term[..., None].astype(np.float32),
            _EYE[N_TYPES][np.minimum(per[..., 4], N_TYPES - 1)],
            _EYE[N_COLOURS][np.minimum(per[..., 5], N_COLOURS - 1)],
        ], axis=-1).reshape(b, -1)
        return np.concatenate([grid, feats, np.eye(self.n_agents, dtype=np.float32)[agents]], axis=1)


def _layer(n_in: int, n_out: int, gain: float = float(np.sqrt(2))) -> nn.Linear:
    layer = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class NormFirst(nn.Sequential):
    """A Sequential that opens with ``LayerNorm(n)`` then ``Linear(n, h)``, the pair that reads a
    network's ~1,000-wide input. With ``fused`` on (:func:`fuse`), the pair runs as one product,

        LN(x) W^T + b = inv (x (gamma * W)^T - mu W gamma) + W beta + b,

    mu and 1/inv the row's mean and standard deviation: the same function to float rounding (so not
    the same bits), without making LN(x) or its gradient; the input needs no gradient, so backward is
    one product, not two. Same parameters, same state_dict keys, either way."""

    fused = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.fused:
            return super().forward(x)
        norm, linear = self[0], self[1]
        mu = x.mean(-1, keepdim=True)  # (torch.var_mean is 40x slower than these on CPU)
        inv = torch.rsqrt((x * x).mean(-1, keepdim=True) - mu * mu + norm.eps)
        y = inv * (x @ (norm.weight[:, None] * linear.weight.T) - mu * (linear.weight @ norm.weight))
        y = y + (linear.weight @ norm.bias + linear.bias)
        for layer in list(self)[2:]:
            y = layer(y)
        return y

    def __getitem__(self, idx: int | slice) -> nn.Module:
        part = super().__getitem__(idx)
        if isinstance(part, NormFirst):  # a slice that still opens with the pair runs as this does
            part.fused = self.fused and isinstance(idx, slice) and (idx.start or 0) == 0 and len(part) >= 2
        return part


def fuse(net: nn.Module, on: bool = True) -> nn.Module:
    """Turn the fused input layer (:class:`NormFirst`) of every part of ``net`` on or off (config
    ``fused_input``); returns ``net``."""
    for m in net.modules():
        if isinstance(m, NormFirst):
            m.fused = on
    return net


def mlp(n_in: int, hidden: int, n_out: int, head_gain: float) -> NormFirst:
    return NormFirst(
        nn.LayerNorm(n_in), _layer(n_in, hidden), nn.ReLU(), nn.LayerNorm(hidden),
        _layer(hidden, hidden), nn.ReLU(), nn.LayerNorm(hidden), _layer(hidden, n_out, head_gain))


class Critic(nn.Module):
    """Centralised: V(global state, agent id), in normalised units."""

    def __init__(self, n_in: int, hidden: int = 64) -> None:
        super().__init__()
        self.net = mlp(n_in, hidden, 1, head_gain=1.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).squeeze(-1)
