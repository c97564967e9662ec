"""Behaviour policies for ``collect``: how the dataset's states are reached.

- ``random``: uniform primitive actions (cheap, but rarely gets past the first door);
- ``skills``: each agent runs a random admissible option until it is done or has run
  ``option_steps`` steps, then draws another (exploratory, reaches the interesting states);
- ``mixed``: ``skills``, but each step takes a random primitive action with ``primitive_prob``;
- ``oracle``: the scripted chooser's option at every step (the expert's states).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from llm4marl.pipeline.options import parse
from llm4marl.pipeline.situation import SituationTracker
from llm4marl.pipeline.skills import skill_done

NUM_ACTIONS = 7
POLICIES = ("random", "skills", "mixed", "oracle")


class Behaviour(Protocol):
    #: the option each agent is running (None: a primitive action), read after :meth:`act`
    current: list[str | None]

    def reset(self, rng: np.random.Generator, tracker: SituationTracker) -> None: ...

    def act(self, live: list[int]) -> dict[int, int]: ...

    def observe(self, actions: dict[int, int]) -> None:
        """Called after the env stepped and the tracker updated."""


class RandomBehaviour:
    BATCH = 4096  # actions drawn at a time: one generator call per step would dominate the cost

    def reset(self, rng: np.random.Generator, tracker: SituationTracker) -> None:
        self.rng, self.current = rng, [None] * tracker.n
        self._draws: list[int] = []

    def act(self, live: list[int]) -> dict[int, int]:
        if len(self._draws) < len(live):
            self._draws = self.rng.integers(0, NUM_ACTIONS, size=self.BATCH).tolist()
        return {a: self._draws.pop() for a in live}

    def observe(self, actions: dict[int, int]) -> None:
        pass


class SkillsBehaviour:
    def __init__(self, option_steps: int = 20, primitive_prob: float = 0.0) -> None:
        self.option_steps = option_steps
        self.primitive_prob = primitive_prob

    def reset(self, rng: np.random.Generator, tracker: SituationTracker) -> None:
        self.rng, self.tracker = rng, tracker
        self.running: list[str | None] = [None] * tracker.n
        self.left = [0] * tracker.n
        self.current = [None] * tracker.n
        self._held_before: list = list(tracker.carrying)

    def act(self, live: list[int]) -> dict[int, int]:
        tracker = self.tracker
        actions = {}
        self._held_before = list(tracker.carrying)
        for a in live:
            option = self.running[a]
            if option is None or self.left[a] <= 0 or option not in tracker.options[a]:
                choices = tracker.options[a]
                option = choices[int(self.rng.integers(len(choices)))]
                self.running[a], self.left[a] = option, self.option_steps
            if self.primitive_prob and self.rng.random() < self.primitive_prob:
                actions[a] = int(self.rng.integers(NUM_ACTIONS))
                self.current[a] = None
            else:
                actions[a] = tracker.skill_action(a, option)
                self.current[a] = option
            self.left[a] -= 1
        return actions

    def observe(self, actions: dict[int, int]) -> None:
        for a, action in actions.items():
            option = self.current[a]  # None when this step's action was a random primitive
            if option is not None and skill_done(parse(option), self._held_before[a],
                                                 self.tracker.carrying[a], action):
                self.running[a] = None


class OracleBehaviour:
    def reset(self, rng: np.random.Generator, tracker: SituationTracker) -> None:
        self.tracker, self.current = tracker, [None] * tracker.n

    def act(self, live: list[int]) -> dict[int, int]:
        tracker = self.tracker
        for a in live:
            self.current[a] = tracker.oracle[a]
        return {a: tracker.skill_action(a, tracker.oracle[a]) for a in live}

    def observe(self, actions: dict[int, int]) -> None:
        pass


def make_behaviour(policy: str, option_steps: int = 20, primitive_prob: float = 0.3) -> Behaviour:
    if policy == "random":
        return RandomBehaviour()
    if policy == "skills":
        return SkillsBehaviour(option_steps)
    if policy == "mixed":
        return SkillsBehaviour(option_steps, primitive_prob)
    if policy == "oracle":
        return OracleBehaviour()
    raise ValueError(f"unknown policy {policy!r}; choose one of {', '.join(POLICIES)}")
