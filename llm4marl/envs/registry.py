"""Versioned env ids, PettingZoo style, and :func:`make`.

An id is ``Name-vN``; the bare ``Name`` resolves to its newest version. A version is bumped whenever
a change could change learning results (layouts, rewards, termination). ``v1`` is multigrid 0.1.0's
``v0`` with the bug fixes of :mod:`llm4marl.envs.worlds`.

Your own world plugs in with :func:`register`: any ``multigrid.base.MultiGridEnv`` subclass works
with the adapter, the agent memory and the text renderer; the scripted chooser (oracle) needs a
``family`` it knows, or your own chooser (see ``llm4marl.pipeline.oracle``).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from llm4marl.envs.adapter import GridParallelEnv
from llm4marl.envs.worlds import BlockedUnlockPickup, DoorKey, LockedHallway, RedBlueDoors
from llm4marl.errors import UserError

#: Keyword arguments every world takes (multigrid's MultiGridEnv.__init__), besides its own.
COMMON_KWARGS = frozenset({
    "agents", "agent_view_size", "max_steps", "joint_reward", "see_through_walls",
    "allow_agent_overlap", "success_termination_mode", "failure_termination_mode", "render_mode",
})
MAX_AGENTS = 6  # multigrid colours agents by index over its 6 colours; more would be ambiguous


@dataclass(frozen=True)
class EnvSpec:
    """One registered world: ``factory(**defaults, **user_kwargs)`` builds it."""

    name: str
    version: int
    factory: Callable[..., Any]
    summary: str
    family: str  # which scripted chooser solves it (llm4marl.pipeline.oracle)
    defaults: dict[str, Any] = field(default_factory=dict)
    extra_kwargs: frozenset[str] = frozenset()

    @property
    def id(self) -> str:
        return f"{self.name}-v{self.version}"

    def kwargs(self, **overrides: Any) -> dict[str, Any]:
        """The resolved keyword arguments: defaults, then the user's, checked."""
        allowed = COMMON_KWARGS | self.extra_kwargs
        unknown = sorted(set(overrides) - allowed)
        if unknown:
            raise UserError(
                f"{self.id} does not take {', '.join(unknown)}; it takes: {', '.join(sorted(allowed))}."
            )
        resolved = {**self.defaults, **overrides}
        agents = resolved.get("agents", 1)
        if not isinstance(agents, int) or not 1 <= agents <= MAX_AGENTS:
            raise UserError(f"agents must be an integer from 1 to {MAX_AGENTS}, got {agents!r}.")
        return resolved


_REGISTRY: dict[str, EnvSpec] = {}
_ID = re.compile(r"^(?P<name>.+)-v(?P<version>\d+)$")


def register(spec: EnvSpec) -> EnvSpec:
    """Add a world under ``spec.id``; re-registering an id replaces it."""
    _REGISTRY[spec.id] = spec
    return spec


def env_ids() -> list[str]:
    return sorted(_REGISTRY)


def specs() -> list[EnvSpec]:
    return [_REGISTRY[i] for i in env_ids()]


def resolve(env_id: str) -> EnvSpec:
    """The spec of ``env_id``; a bare name gives its newest version."""
    if env_id in _REGISTRY:
        return _REGISTRY[env_id]
    versions = [s for s in _REGISTRY.values() if s.name == env_id]
    if versions:
        return max(versions, key=lambda s: s.version)
    match = _ID.match(env_id)
    hint = ""
    if match and any(s.name == match["name"] for s in _REGISTRY.values()):
        hint = f" {match['name']} has versions: " + ", ".join(
            s.id for s in specs() if s.name == match["name"]) + "."
    raise UserError(f"unknown env id {env_id!r}.{hint} Valid ids: {', '.join(env_ids())}.")


def make(env_id: str, seed: int | None = None, **kwargs: Any) -> GridParallelEnv:
    """Build the PettingZoo ``ParallelEnv`` for ``env_id`` (a versioned id or a bare name).

    ``seed`` seeds the first ``reset()`` that is called without one; ``kwargs`` override the
    world's defaults (``agents=3``, ``max_steps=200``, ...).
    """
    spec = resolve(env_id)
    world = spec.factory(**spec.kwargs(**kwargs))
    return GridParallelEnv(world, spec.id, seed=seed)


def _multigrid(name: str, cls: type, summary: str, family: str, extra: set[str], **defaults: Any) -> None:
    register(EnvSpec(name, 1, cls, summary, family, {"agents": 2, **defaults}, frozenset(extra)))


_multigrid("RedBlueDoors-6x6", RedBlueDoors, "open the red door, then the blue one (blue first fails)",
           "redbluedoors", set(), size=6)
_multigrid("RedBlueDoors-8x8", RedBlueDoors, "the same in a larger room", "redbluedoors", set(), size=8)
for _rooms in (2, 4, 6):
    _multigrid(f"LockedHallway-{_rooms}Rooms", LockedHallway,
               f"unlock {_rooms} rooms off a hallway; each key may lie in another locked room",
               "lockedhallway", {"room_size", "max_hallway_keys", "max_keys_per_room"},
               num_rooms=_rooms)
_multigrid("BlockedUnlockPickup", BlockedUnlockPickup,
           "move the ball blocking a locked door, unlock it, pick up the box behind it",
           "blockedunlockpickup", {"room_size"})
register(EnvSpec("SimpleDoorKey", 1, DoorKey, "single agent (LLM4Teach): find the key, open the locked door",
                 "doorkey", {"agents": 1, "lava": False}, frozenset({"size", "min_room", "max_room"})))
register(EnvSpec("LavaDoorKey", 1, DoorKey, "SimpleDoorKey plus a lava tile that ends the episode with 0",
                 "doorkey", {"agents": 1, "lava": True}, frozenset({"size", "min_room", "max_room"})))
