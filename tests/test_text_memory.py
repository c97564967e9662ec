"""Agent memory, the text c(s) and the context id."""

from __future__ import annotations

import hashlib

import numpy as np
from multigrid.core.constants import Color, State

from llm4marl.envs import make
from llm4marl.envs.memory import AGENT, BALL, DOOR, KEY, LAVA, UNSEEN
from llm4marl.pipeline.situation import SituationTracker
from llm4marl.pipeline.text import context_id, describe, nearest_sentences

RED, BLUE, GREY, YELLOW = (Color.red.to_index(), Color.blue.to_index(), Color.grey.to_index(),
                           Color.yellow.to_index())
LOCKED, CLOSED, OPEN = State.locked.to_index(), State.closed.to_index(), State.open.to_index()


def test_golden_text_of_the_paper_example():
    text = describe(0, [(DOOR, BLUE, LOCKED), (KEY, RED, 0)], None, [(1, None)])
    assert text == "You are agent 1. Agent 1 sees a red key, a locked blue door and agent 2, and holds nothing."


def test_golden_text_holding_and_seeing_a_holder():
    text = describe(1, [(DOOR, RED, OPEN), (BALL, GREY, 0), (BALL, GREY, 0), (LAVA, RED, 0)],
                    (KEY, YELLOW), [(0, (KEY, BLUE))])
    assert text == ("You are agent 2. Agent 2 sees two grey balls, an open red door, lava and agent 1 "
                    "holding a blue key, and holds a yellow key.")


def test_golden_text_seeing_nothing():
    assert describe(0, [], None) == "You are agent 1. Agent 1 sees nothing, and holds nothing."


def test_text_is_canonical_whatever_the_order():
    objects = [(KEY, RED, 0), (DOOR, BLUE, LOCKED), (DOOR, RED, CLOSED), (BALL, GREY, 0)]
    texts = {describe(0, order, None, [(2, None), (1, None)]) for order in
             (objects, objects[::-1], objects[1:] + objects[:1])}
    assert len(texts) == 1


def test_golden_text_of_a_real_env():
    env = make("RedBlueDoors-6x6")
    obs, _ = env.reset(seed=0)
    tracker = SituationTracker(env)
    tracker.reset(obs)
    assert tracker.texts == [
        "You are agent 1. Agent 1 sees a closed red door, a closed blue door and agent 2, and holds nothing.",
        "You are agent 2. Agent 2 sees a closed blue door and agent 1, and holds nothing.",
    ]
    assert tracker.context_id == "400608d518d86f80"


def test_context_id_is_sha256_of_the_joint_text():
    assert context_id(["a", "b"]) == hashlib.sha256(b"a\nb").hexdigest()[:16] == "7e18f737311b2dc3"
    assert context_id(["a", "b"]) != context_id(["b", "a"])


def test_golden_text_v2_says_who_is_nearest():
    text = describe(0, [(DOOR, BLUE, CLOSED), (DOOR, RED, CLOSED), (KEY, RED, 0)], None, [(1, None)],
                    nearest=[(DOOR, BLUE, 1), (DOOR, RED, 0), (KEY, RED, 0)])
    assert text == ("You are agent 1. Agent 1 sees a red key, a closed red door, a closed blue door and agent 2, "
                    "and holds nothing. Agent 1 is nearest to the red key and the red door. "
                    "Agent 2 is nearest to the blue door.")
    assert nearest_sentences([]) == ""


def test_context_id_names_the_text_version():
    assert context_id(["a", "b"], 1) == context_id(["a", "b"])  # v1 ids are unchanged
    assert context_id(["a", "b"], 2) == hashlib.sha256(b"text v2\na\nb").hexdigest()[:16] != context_id(["a", "b"])


def _walk(env_id: str, seed: int, version: int, steps: int = 120):
    """(texts, context id, chooser's options, positions) at every step of one seeded random walk."""
    env = make(env_id)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    tracker = SituationTracker(env, text_version=version)
    tracker.reset(obs)
    out = []
    for _ in range(steps):
        if not env.agents:
            break
        out.append((list(tracker.texts), tracker.context_id, list(tracker.oracle), tracker.positions.copy(),
                    [dict((o[:2], o) for o in objs) for objs in tracker.objects], tracker.memory.maps.copy()))
        obs, *_ = env.step({a: int(rng.integers(0, 7)) for a in env.agents})
        tracker.update(obs)
    return out


def test_text_v2_is_v1_plus_who_is_nearest_to_each_remembered_door_and_key():
    for env_id, seed in (("RedBlueDoors-6x6", 1), ("LockedHallway-2Rooms", 3)):
        v1, v2 = _walk(env_id, seed, 1), _walk(env_id, seed, 2)
        facts_seen = set()
        for (t1, cid1, oracle1, pos, objects, maps), (t2, cid2, oracle2, *_) in zip(v1, v2, strict=True):
            assert oracle1 == oracle2  # the chooser does not depend on the text
            assert cid1 != cid2
            for a, (one, two) in enumerate(zip(t1, t2, strict=True)):
                assert two.startswith(one)
                for t, c in objects[a]:
                    if t not in (DOOR, KEY):
                        continue
                    xs, ys = np.nonzero((maps[a][..., 0] == t) & (maps[a][..., 1] == c))
                    dist = [min(abs(p[0] - x) + abs(p[1] - y) for x, y in zip(xs, ys, strict=True)) for p in pos]
                    nearest = int(np.argmin(dist))
                    name = f"{Color.from_index(c).value} {'door' if t == DOOR else 'key'}"
                    sentence = next(s for s in two[len(one):].split(".") if f"the {name}" in s)
                    assert sentence.strip().startswith(f"Agent {nearest + 1} is nearest to"), (two, dist)
                    facts_seen.add((env_id, nearest != a))
        assert {(env_id, True), (env_id, False)} <= facts_seen  # both "I am nearest" and "another is"


def test_text_v2_of_a_single_agent_env_reads_as_v1():
    (t1, cid1, *_), (t2, cid2, *_) = _walk("SimpleDoorKey", 0, 1, 1)[0], _walk("SimpleDoorKey", 0, 2, 1)[0]
    assert t1 == t2 and cid1 != cid2


def test_memory_agrees_with_the_world_where_it_looks():
    """Every cell in view now is remembered exactly as the world holds it (agents aside)."""
    for env_id in ("LockedHallway-4Rooms", "RedBlueDoors-8x8", "LavaDoorKey"):
        env = make(env_id)
        rng = np.random.default_rng(0)
        obs, _ = env.reset(seed=2)
        tracker = SituationTracker(env)
        tracker.reset(obs)
        memory = tracker.memory
        for _ in range(150):
            if not env.agents:
                break
            obs, *_ = env.step({a: int(rng.integers(0, 7)) for a in env.agents})
            tracker.update(obs)
            grid = env.world.grid.state
            agents_at = {tuple(p) for p in np.asarray(env.world.agent_states.pos)}
            for a in range(tracker.n):
                in_view = memory.seen_at[a] == memory.clock
                for x, y in np.argwhere(in_view):
                    if (x, y) in agents_at:
                        continue
                    assert tuple(memory.maps[a, x, y]) == tuple(grid[x, y]), (env_id, a, x, y)
                assert not (memory.maps[a, ..., 0] == AGENT).any()
            # never-seen cells stay unseen
            assert ((memory.seen_at == -1) == (memory.maps[..., 0] == UNSEEN)).all()


def test_text_follows_what_an_agent_picks_up():
    """Scripted: agent 1 of LockedHallway-2Rooms (seed 3) picks up the blue key it sees."""
    env = make("LockedHallway-2Rooms")
    obs, _ = env.reset(seed=3)
    tracker = SituationTracker(env)
    tracker.reset(obs)
    assert tracker.texts[0] == ("You are agent 1. Agent 1 sees a blue key and a locked grey door, "
                                "and holds nothing.")
    for _ in range(30):
        if tracker.carrying[0] is not None:
            break
        obs, *_ = env.step({"agent_0": tracker.skill_action(0, "pick up blue key"), "agent_1": 6})
        tracker.update(obs)
    assert tracker.carrying[0] == (KEY, BLUE)
    assert tracker.texts[0].endswith("and holds a blue key.")
    assert "sees a blue key" not in tracker.texts[0]
    assert "drop blue key" in tracker.options[0] and "pick up blue key" not in tracker.options[0]
