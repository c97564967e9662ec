"""Admissible options, scripted skills and the scripted chooser."""

from __future__ import annotations

import numpy as np
import pytest
from multigrid.core.constants import Color, State

from llm4marl.envs import env_ids
from llm4marl.envs.memory import BALL, BOX, DOOR, EMPTY, KEY, LAVA, WALL
from llm4marl.pipeline import oracle
from llm4marl.pipeline.options import VOCABULARY, admissible, parse
from llm4marl.pipeline.oracle import (
    choose_blockedunlockpickup_local,
    choose_lockedhallway_local,
    choose_redbluedoors_local,
)
from llm4marl.pipeline.rollout import oracle_episode
from llm4marl.pipeline.skills import FORWARD, LEFT, NOOP, PICKUP, RIGHT, TOGGLE, skill_action

RED, BLUE, GREY = Color.red.to_index(), Color.blue.to_index(), Color.grey.to_index()
LOCKED, CLOSED, OPEN = State.locked.to_index(), State.closed.to_index(), State.open.to_index()


def test_admissible_options_follow_what_is_seen_and_held():
    seen = [(KEY, RED, 0), (DOOR, BLUE, LOCKED), (DOOR, RED, CLOSED), (BALL, GREY, 0)]
    assert admissible(seen, None) == (
        "explore", "go to red key", "go to grey ball", "go to red door", "go to blue door",
        "pick up red key", "pick up grey ball", "open red door", "wait")
    held = admissible([(DOOR, BLUE, LOCKED)], (KEY, BLUE))
    assert held == ("explore", "go to blue door", "open blue door", "drop blue key", "wait")
    # a locked door is no option without its key, an open one never
    assert "open blue door" not in admissible([(DOOR, BLUE, LOCKED)], (KEY, RED))
    assert "open red door" not in admissible([(DOOR, RED, OPEN)], None)
    assert admissible([], None) == ("explore", "wait")


def test_vocabulary_is_unique_and_parses_back():
    assert len(set(VOCABULARY)) == len(VOCABULARY)
    assert all(str(parse(name)) == name for name in VOCABULARY)
    with pytest.raises(KeyError, match="unknown option 'fly'"):
        parse("fly")


def _room(width=7, height=5):
    """A remembered map: walls around, empty inside."""
    memory = np.zeros((width, height, 3), dtype=np.uint8)
    memory[..., 0] = WALL
    memory[1:-1, 1:-1, 0] = EMPTY
    return memory


def test_go_to_walks_then_faces_then_stops():
    memory = _room()
    memory[5, 2] = (KEY, RED, 0)
    free = np.zeros((0, 2), np.int64)  # where the agents stand: none in the way
    option = parse("go to red key")
    # at (1, 2) facing right: walk forward
    assert skill_action(option, memory, (1, 2), 0, free) == FORWARD
    # next to the key facing up: turn right to face it
    assert skill_action(option, memory, (4, 2), 3, free) == RIGHT
    # facing it: done
    assert skill_action(option, memory, (4, 2), 0, free) == NOOP
    assert skill_action(parse("pick up red key"), memory, (4, 2), 0, free) == PICKUP


def test_open_toggles_only_when_facing_the_door():
    memory = _room()
    memory[6, 2] = (DOOR, BLUE, CLOSED)
    free = np.zeros((0, 2), np.int64)  # where the agents stand: none in the way
    assert skill_action(parse("open blue door"), memory, (5, 2), 0, free) == TOGGLE
    assert skill_action(parse("open blue door"), memory, (5, 2), 1, free) == LEFT


def test_skills_never_walk_into_lava_nor_unseen_cells():
    memory = _room()
    memory[3, 1:4] = (LAVA, RED, 0)  # a lava wall with one gap at (3, 3)? no: full column
    memory[3, 3] = (EMPTY, 0, 0)
    memory[5, 1] = (KEY, RED, 0)
    free = np.zeros((0, 2), np.int64)  # where the agents stand: none in the way
    option = parse("go to red key")
    pos, d = (2, 1), 0  # facing the lava at (3, 1)
    for _ in range(20):
        action = skill_action(option, memory, pos, d, free)
        if action == NOOP:
            break
        if action == FORWARD:
            nxt = (pos[0] + (1, 0, -1, 0)[d], pos[1] + (0, 1, 0, -1)[d])
            assert memory[nxt][0] != LAVA
            pos = nxt
        else:
            d = (d + (1 if action == RIGHT else -1)) % 4
    assert action == NOOP and pos in ((4, 1), (5, 2))


def test_unreachable_target_falls_back_to_exploring():
    memory = _room()
    memory[5, 2] = (KEY, RED, 0)
    memory[4, 1:4, 0] = WALL  # walled off
    memory[2, 3, 0] = 0  # an unseen cell to explore
    free = np.zeros((0, 2), np.int64)  # where the agents stand: none in the way
    explore = skill_action(parse("explore"), memory, (1, 1), 0, free)
    assert skill_action(parse("go to red key"), memory, (1, 1), 0, free) == explore


def test_drop_avoids_the_cells_beside_doors():
    memory = _room()
    memory[6, 2] = (DOOR, BLUE, CLOSED)
    free = np.zeros((0, 2), np.int64)  # where the agents stand: none in the way
    drop = parse("drop red key")
    # facing (5, 2), beside the door: not there
    assert skill_action(drop, memory, (4, 2), 0, free) != 4
    # facing (3, 2), far from the door: drop
    assert skill_action(drop, memory, (2, 2), 0, free) == 4
    # but not onto another agent
    occupied = np.array([[2, 2], [3, 2]])  # the agent itself, and another agent where it would drop
    assert skill_action(drop, memory, (2, 2), 0, occupied) != 4


@pytest.mark.parametrize("env_id", env_ids())
def test_scripted_chooser_solves_every_env(env_id):
    results = [oracle_episode(env_id, seed) for seed in range(30)]
    assert np.mean([r.success for r in results]) >= 0.98
    assert all(r.choices_admissible for r in results)
    assert all(r.reward > 0 for r in results if r.success)


@pytest.mark.parametrize("env_id,agents", [("RedBlueDoors-6x6", 1), ("RedBlueDoors-6x6", 3),
                                           ("LockedHallway-4Rooms", 1), ("LockedHallway-2Rooms", 4),
                                           ("BlockedUnlockPickup", 1), ("BlockedUnlockPickup", 3),
                                           ("SimpleDoorKey", 2)])
def test_scripted_chooser_with_other_agent_counts(env_id, agents):
    results = [oracle_episode(env_id, seed, agents=agents) for seed in range(15)]
    assert np.mean([r.success for r in results]) >= 0.98


@pytest.mark.slow
@pytest.mark.parametrize("env_id", env_ids())
def test_scripted_chooser_over_100_seeds(env_id):
    assert np.mean([oracle_episode(env_id, seed).success for seed in range(100)]) >= 0.98


@pytest.mark.parametrize("env_id,agents", [("RedBlueDoors-6x6", 2), ("RedBlueDoors-6x6", 3),
                                           ("LockedHallway-2Rooms", 2), ("LockedHallway-4Rooms", 2),
                                           ("LockedHallway-4Rooms", 3), ("SimpleDoorKey", 1), ("LavaDoorKey", 1),
                                           ("BlockedUnlockPickup", 1), ("BlockedUnlockPickup", 2),
                                           ("BlockedUnlockPickup", 3)])
def test_the_local_chooser_solves_its_envs(env_id, agents):
    results = [oracle_episode(env_id, seed, chooser="local", agents=agents) for seed in range(30)]
    assert all(r.success for r in results) and all(r.choices_admissible for r in results)


def test_on_redbluedoors_the_local_chooser_is_slower_than_the_full_one():
    local = [oracle_episode("RedBlueDoors-6x6", seed, chooser="local").steps for seed in range(30)]
    full = [oracle_episode("RedBlueDoors-6x6", seed).steps for seed in range(30)]
    assert np.mean(local) > 1.5 * np.mean(full)  # agent 0 opens the red door, not whoever is nearer


def test_the_local_lockedhallway_chooser():
    green, blue, red = Color.green.to_index(), Color.blue.to_index(), Color.red.to_index()
    locked, opened = State.locked.to_index(), State.open.to_index()
    seen = ((DOOR, green, locked), (DOOR, blue, opened), (KEY, green, 0), (KEY, blue, 0), (KEY, red, 0))
    # keys whose door is locked or unseen (red, green in colour order; not blue: its door is open),
    # agent i the i-th
    assert choose_lockedhallway_local(0, seen, None) == "pick up red key"
    assert choose_lockedhallway_local(1, seen, None) == "pick up green key"
    assert choose_lockedhallway_local(2, seen, None) == "pick up red key"
    assert choose_lockedhallway_local(0, seen, (KEY, green)) == "open green door"
    assert choose_lockedhallway_local(0, seen, (KEY, red)) == "explore"  # its door not seen yet
    assert choose_lockedhallway_local(0, seen, (KEY, blue)) == "drop blue key"  # its door is open
    assert choose_lockedhallway_local(0, ((DOOR, blue, opened),), None) == "explore"


def test_the_local_chooser_reads_only_what_its_agent_remembers():
    red, blue = Color.red.to_index(), Color.blue.to_index()
    closed, opened = State.closed.to_index(), State.open.to_index()
    both = ((DOOR, red, closed), (DOOR, blue, closed))
    assert choose_redbluedoors_local(0, both, None) == "open red door"
    assert choose_redbluedoors_local(1, both, None) == "go to red door"  # by index, not by who is nearer
    assert choose_redbluedoors_local(1, ((DOOR, blue, closed),), None) == "explore"  # red never seen
    # the blue door only once this agent has seen the red one open, whoever opened it
    assert choose_redbluedoors_local(1, ((DOOR, red, opened), (DOOR, blue, closed)), None) == "open blue door"
    assert choose_redbluedoors_local(0, ((DOOR, red, opened),), None) == "explore"  # blue not seen yet


def test_the_local_blockedunlockpickup_chooser_reads_where_the_ball_lies():
    purple, yellow, grey = Color.purple.to_index(), Color.yellow.to_index(), Color.grey.to_index()
    locked, opened = State.locked.to_index(), State.open.to_index()
    memory = np.zeros((8, 5, 3), dtype=np.uint8)
    memory[4, 2] = (DOOR, yellow, locked)
    memory[3, 2] = (BALL, purple, 0)  # in front of the door, the agents' side
    memory[1, 1] = (KEY, yellow, 0)
    seen = ((BALL, purple, 0), (DOOR, yellow, locked), (KEY, yellow, 0))
    # free agents split the tasks by index: the ball first, then the key
    assert choose_blockedunlockpickup_local(0, seen, None, memory) == "pick up purple ball"
    assert choose_blockedunlockpickup_local(1, seen, None, memory) == "pick up yellow key"
    assert choose_blockedunlockpickup_local(2, seen, None, memory) == "pick up purple ball"
    assert choose_blockedunlockpickup_local(0, seen, (BALL, purple), memory) == "drop purple ball"
    # a key holder that remembers the door blocked: agent 0 puts the key down, another goes to look
    assert choose_blockedunlockpickup_local(0, seen, (KEY, yellow), memory) == "drop yellow key"
    assert choose_blockedunlockpickup_local(1, seen, (KEY, yellow), memory) == "go to purple ball"
    moved = memory.copy()
    moved[3, 2], moved[1, 3] = (EMPTY, 0, 0), (BALL, purple, 0)  # the ball lies elsewhere now
    assert choose_blockedunlockpickup_local(1, seen, (KEY, yellow), moved) == "open yellow door"
    assert choose_blockedunlockpickup_local(0, seen, None, moved) == "pick up yellow key"
    unseen_key = ((BALL, purple, 0), (DOOR, yellow, locked))
    assert choose_blockedunlockpickup_local(1, unseen_key, None, moved) == "explore"
    moved[4, 2], moved[6, 2] = (DOOR, yellow, opened), (BOX, grey, 0)
    behind = ((BALL, purple, 0), (BOX, grey, 0), (DOOR, yellow, opened), (KEY, yellow, 0))
    assert choose_blockedunlockpickup_local(0, behind, None, moved) == "pick up grey box"
    assert choose_blockedunlockpickup_local(0, behind, (KEY, yellow), moved) == "drop yellow key"
    assert choose_blockedunlockpickup_local(0, behind, (BOX, grey), moved) == "wait"


def test_no_local_chooser_is_a_clear_error(monkeypatch):
    from llm4marl.envs import make
    from llm4marl.errors import UserError
    from llm4marl.pipeline.situation import SituationTracker

    monkeypatch.delitem(oracle._LOCAL_CHOOSERS, "blockedunlockpickup")  # as a family of a user's own would be
    with pytest.raises(UserError, match=r"no local chooser for the 'blockedunlockpickup' envs.*--teacher oracle"):
        SituationTracker(make("BlockedUnlockPickup"), oracle="local")
