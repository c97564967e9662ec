"""What every agent knows at a step: its memory, its text c(s), the joint context id, its admissible
options and the scripted chooser's option. One :class:`SituationTracker` follows one env.

Everything derived is cached on what it depends on (the remembered objects change a few times an
episode, not every step), so following an env costs a small fraction of stepping it
(``benchmarks/collect.py`` measures it).
"""

from __future__ import annotations

import numpy as np
from multigrid.core.agent import AgentState

from llm4marl.envs.adapter import GridParallelEnv
from llm4marl.envs.memory import DOOR, EMPTY, KEY, UNSEEN, AgentMemory, seen_objects
from llm4marl.envs.registry import resolve
from llm4marl.pipeline import text as textmod
from llm4marl.pipeline.options import admissible, parse
from llm4marl.pipeline.oracle import chooser_for, local_chooser_for, local_reads_map
from llm4marl.pipeline.skills import option_codes, skill_actions_kernel, skill_mixture

_CARRY = slice(AgentState.CARRYING.start, AgentState.CARRYING.start + 2)
_POS, _DIR = AgentState.POS, AgentState.DIR


class SituationTracker:
    """Follows one :class:`GridParallelEnv`: call :meth:`reset` after ``env.reset`` and
    :meth:`update` after every ``env.step`` with the observations it returned.

    After each call: ``texts[a]``, ``context_id``, ``options[a]`` (admissible option strings),
    ``oracle[a]`` (the chooser's option, one of ``options[a]``), ``carrying[a]`` ((type, colour) or
    None) for every agent index ``a``.

    ``oracle``: which chooser fills ``oracle``: True or ``"full"`` the full-state one, ``"local"`` the
    one that decides on each agent's own memory (``pipeline.oracle``), False or None none (faster).
    """

    def __init__(self, env: GridParallelEnv, oracle: bool | str | None = True, text_version: int = 1) -> None:
        if text_version not in textmod.TEXT_VERSIONS:
            raise ValueError(f"text version {text_version} is not one of {textmod.TEXT_VERSIONS}")
        self.env = env
        world = env.world
        self.n = world.num_agents
        self.text_version = text_version
        self._says_nearest = text_version >= 2 and self.n > 1
        self.memory = AgentMemory(self.n, world.width, world.height)
        if oracle not in (True, False, None, "full", "local"):
            raise ValueError(f"oracle must be a bool, None, 'full' or 'local', not {oracle!r}")
        family = resolve(env.env_id).family
        self._chooser = chooser_for(family) if oracle in (True, "full") else None
        self._local = local_chooser_for(family) if oracle == "local" else None
        self._local_reads_map = oracle == "local" and local_reads_map(family)
        self._images = np.zeros((self.n, env.view_size, env.view_size, 3), dtype=np.uint8)
        self._text_cache: dict[tuple, str] = {}
        self._id_cache: dict[tuple[str, ...], str] = {}
        self._options_cache: dict[tuple, tuple[str, ...]] = {}
        self._oracle_key: tuple | None = None
        self.objects: list[tuple] = [()] * self.n
        self.seen: list[frozenset] = [frozenset()] * self.n
        #: text v2: per agent, (type, colour, cells [m, 2]) of each door and key kind it remembers
        self._cells: list[tuple[tuple[int, int, np.ndarray], ...]] = [()] * self.n
        self.texts: list[str] = [""] * self.n
        self.options: list[tuple[str, ...]] = [()] * self.n
        self.oracle: list[str] = [""] * self.n
        self.carrying: list[tuple[int, int] | None] = [None] * self.n
        self.context_id = ""

    # -- following the env -------------------------------------------------------------------------
    def reset(self, observations: dict[str, dict]) -> None:
        self._oracle_key = None
        self._signature: tuple[bytes, bytes] | None = None
        self._read_images(observations)
        self._read_poses()
        self.memory.reset(self._images, self.positions, self.directions)
        self._derive()

    def update(self, observations: dict[str, dict]) -> None:
        """Fold in one step's observations (agents already finished keep their last view)."""
        self._read_images(observations)
        self._read_poses()
        self.memory.update(self._images, self.positions, self.directions)
        self._derive()

    def _read_poses(self) -> None:
        states = np.asarray(self.env.world.agent_states).view(np.ndarray)
        self.positions = states[:, _POS].astype(np.int64)   # [n, 2], as of the last reset/update
        self.directions = states[:, _DIR].astype(np.int64)  # [n]
        self._carry = states[:, _CARRY]

    def _read_images(self, observations: dict[str, dict]) -> None:
        index = self.env.agent_index
        for name, ob in observations.items():
            self._images[index[name]] = ob["image"]

    def _derive(self) -> None:
        carry = self._carry
        changed = self.memory.objects_changed
        for a in np.flatnonzero(changed):
            self.objects[a] = seen_objects(self.memory.maps[a])
            self.seen[a] = frozenset((o[0], o[1]) for o in self.objects[a])
            if self._says_nearest:
                self._cells[a] = self._errand_cells(a)
        nearest = tuple(self._nearest(a) for a in range(self.n)) if self._says_nearest else ()
        # Texts, options and choices depend only on remembered objects, what agents hold, who
        # sees whom (and in text v2 who is nearest to what): most steps change none of them.
        signature = (carry.tobytes(), self.memory.visible.tobytes(), nearest)
        if signature == self._signature and not changed.any():
            return
        self._signature = signature
        for a in range(self.n):
            t, c = int(carry[a, 0]), int(carry[a, 1])
            self.carrying[a] = None if t in (EMPTY, UNSEEN) else (t, c)
        visible = self.memory.visible
        for a in range(self.n):
            others = tuple((b, self.carrying[b]) for b in range(self.n) if visible[a, b] and b != a)
            facts = nearest[a] if nearest else ()
            key = (a, self.objects[a], self.carrying[a], others, facts)
            text = self._text_cache.get(key)
            if text is None:
                text = self._text_cache[key] = textmod.describe(a, self.objects[a], self.carrying[a], others, facts)
            self.texts[a] = text
            okey = (self.objects[a], self.carrying[a])
            opts = self._options_cache.get(okey)
            if opts is None:
                opts = self._options_cache[okey] = admissible(self.objects[a], self.carrying[a])
            self.options[a] = opts
        joint = tuple(self.texts)
        cid = self._id_cache.get(joint)
        if cid is None:
            cid = self._id_cache[joint] = textmod.context_id(joint, self.text_version)
        self.context_id = cid
        if self._chooser is not None:
            self._choose()
        elif self._local is not None:
            for a in range(self.n):
                extra = (self.memory.maps[a],) if self._local_reads_map else ()
                choice = self._local(a, self.objects[a], self.carrying[a], *extra)
                self.oracle[a] = choice if choice in self.options[a] else "explore"

    def _errand_cells(self, a: int) -> tuple[tuple[int, int, np.ndarray], ...]:
        types = self.memory.maps[a][..., 0]
        out = []
        for t, c in sorted({(o[0], o[1]) for o in self.objects[a] if o[0] in (DOOR, KEY)}):
            xs, ys = np.nonzero((types == t) & (self.memory.maps[a][..., 1] == c))
            out.append((t, c, np.stack([xs, ys], axis=1)))
        return tuple(out)

    def _nearest(self, a: int) -> tuple[tuple[int, int, int], ...]:
        """(type, colour, nearest agent) for each door and key kind agent ``a`` remembers: the agent
        (any, seen or not) with the least Manhattan distance to its nearest remembered cell, ties to
        the lower index -- the chooser's rule."""
        pos = self.positions
        return tuple((t, c, int(np.abs(pos[:, None, :] - cells[None]).sum(-1).min(1).argmin()))
                     for t, c, cells in self._cells[a])

    def _choose(self) -> None:
        world = self.env.world
        key = (hash(world.grid.state.tobytes()), tuple(self.carrying), tuple(self.objects))
        if key == self._oracle_key:
            return
        self._oracle_key = key
        choices = self._chooser(world, self.seen, self.carrying)  # type: ignore[misc]
        for a, choice in enumerate(choices):
            self.oracle[a] = choice if choice in self.options[a] else "explore"

    # -- acting -----------------------------------------------------------------------------------
    def skill_action(self, a: int, option: str) -> int:
        """Agent ``a``'s primitive action under ``option`` (an option string) right now."""
        return self.skill_actions(a, (option,))[0]

    def skill_actions(self, a: int, options: tuple[str, ...] | list[str]) -> list[int]:
        """Agent ``a``'s primitive action under each of ``options`` in the state of the last
        :meth:`reset` / :meth:`update`."""
        return self.skill_actions_coded(a, option_codes([parse(o) for o in options])).tolist()

    def skill_actions_coded(self, a: int, codes: np.ndarray) -> np.ndarray:
        """:meth:`skill_actions` of options given as :func:`~llm4marl.pipeline.skills.option_codes`
        (the teacher caches them): one compiled call, no parsing."""
        pos = self.positions
        return skill_actions_kernel(codes, self.memory.maps[a], pos[a, 0], pos[a, 1], self.directions[a], pos,
                                    self.memory.seen_at[a], True)

    def skill_mixture(self, a: int, codes: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """sum_k weights[k] pi_k(.|s) over the 7 primitive actions, normalised (float32)."""
        return skill_mixture(codes, weights, self.memory.maps, self.memory.seen_at, self.positions, self.directions, a)
