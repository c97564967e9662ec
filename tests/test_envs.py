"""The env contract on every id: PettingZoo's own tests, seeding, state(), the fixed bugs."""

from __future__ import annotations

import numpy as np
import pytest
from multigrid.core.actions import Action
from multigrid.envs import RedBlueDoorsEnv
from pettingzoo.test import parallel_api_test, parallel_seed_test

from llm4marl.envs import env_ids, make, resolve
from llm4marl.envs.memory import DOOR, KEY, LAVA
from llm4marl.errors import UserError

ALL_IDS = env_ids()
REQUIRED = {
    "RedBlueDoors-6x6-v1", "RedBlueDoors-8x8-v1", "LockedHallway-2Rooms-v1", "LockedHallway-4Rooms-v1",
    "LockedHallway-6Rooms-v1", "BlockedUnlockPickup-v1", "SimpleDoorKey-v1", "LavaDoorKey-v1",
}


def test_required_ids_are_registered():
    assert set(ALL_IDS) >= REQUIRED


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_pettingzoo_parallel_api(env_id):
    parallel_api_test(make(env_id), num_cycles=400)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_pettingzoo_parallel_seed(env_id):
    parallel_seed_test(lambda: make(env_id), num_cycles=400)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_reset_seed_reproduces_layout(env_id):
    env = make(env_id)
    env.reset(seed=11)
    first = env.state()
    env.reset(seed=12)
    other = env.state()
    env.reset(seed=11)
    assert np.array_equal(env.state(), first)
    # and a fresh env built later agrees too (multigrid 0.1.0 failed both)
    fresh = make(env_id)
    fresh.reset(seed=11)
    assert np.array_equal(fresh.state(), first)
    assert not np.array_equal(other, first)


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_state_matches_state_space(env_id):
    env = make(env_id)
    env.reset(seed=0)
    state = env.state()
    assert state.dtype == np.uint8
    assert env.state_space.contains(state)
    obs, *_ = env.step({a: 2 for a in env.agents})
    for agent, ob in obs.items():
        assert env.observation_space(agent).contains(ob)


def test_make_seed_seeds_first_reset():
    a, b = make("RedBlueDoors-6x6", seed=5), make("RedBlueDoors-6x6")
    a.reset()
    b.reset(seed=5)
    assert np.array_equal(a.state(), b.state())


def test_bare_name_resolves_to_newest_version():
    assert resolve("RedBlueDoors-6x6").id == "RedBlueDoors-6x6-v1"
    assert make("LockedHallway-2Rooms").env_id == "LockedHallway-2Rooms-v1"


def test_unknown_id_lists_valid_ids():
    with pytest.raises(UserError) as info:
        make("RedBlueDoor-6x6")
    message = str(info.value)
    assert "unknown env id 'RedBlueDoor-6x6'" in message
    assert all(i in message for i in ALL_IDS)


def test_unknown_version_names_known_versions():
    with pytest.raises(UserError, match="RedBlueDoors-6x6 has versions: RedBlueDoors-6x6-v1"):
        resolve("RedBlueDoors-6x6-v7")


def test_bad_kwargs_are_clear_errors():
    with pytest.raises(UserError, match="does not take colour"):
        make("RedBlueDoors-6x6", colour="red")
    with pytest.raises(UserError, match="agents must be an integer from 1 to 6"):
        make("RedBlueDoors-6x6", agents=0)


def test_agent_count_is_a_kwarg():
    env = make("LockedHallway-2Rooms", agents=3)
    obs, infos = env.reset(seed=0)
    assert env.agents == ["agent_0", "agent_1", "agent_2"] == list(obs) == list(infos)
    assert len(make("SimpleDoorKey").possible_agents) == 1
    assert len(make("RedBlueDoors-8x8").possible_agents) == 2


def _rbd_in_front_of_blue(red_open: bool):
    env = make("RedBlueDoors-6x6")
    env.reset(seed=0)
    world = env.world
    x, y = world.blue_door.cur_pos
    for agent in world.agents:  # both agents stand in front of the blue door, facing it
        agent.state.pos = (x - 1, y)
        agent.state.dir = 0
    if red_open:
        world.red_door.is_open = True
        world.grid.update(*world.red_door.cur_pos)
    return env


def test_redbluedoors_two_agents_opening_blue_together_succeed():
    env = _rbd_in_front_of_blue(red_open=True)
    _, rewards, terms, _, infos = env.step({a: int(Action.toggle) for a in env.agents})
    assert all(terms.values()) and all(i["success"] for i in infos.values())
    assert all(r > 0.9 for r in rewards.values())
    assert env.agents == []


def test_multigrid_original_misses_the_double_toggle():
    """Documents the upstream bug the adapter fixes: if this starts failing, multigrid fixed it."""
    world = RedBlueDoorsEnv(size=6, agents=2)
    world.reset(seed=0)
    y = next(p for p, o in world.grid.world_objects.items() if o is world.blue_door)
    for agent in world.agents:
        agent.state.pos = (y[0] - 1, y[1])
        agent.state.dir = 0
    world.red_door.is_open = True
    _, rewards, terms, _, _ = world.step({0: Action.toggle, 1: Action.toggle})
    assert not any(terms.values()) and not any(rewards.values())


def test_redbluedoors_blue_first_fails_and_recloses():
    env = _rbd_in_front_of_blue(red_open=False)
    actions = {"agent_0": int(Action.toggle), "agent_1": int(Action.done)}
    _, rewards, terms, _, infos = env.step(actions)
    assert all(terms.values()) and not any(i["success"] for i in infos.values())
    assert all(r == 0 for r in rewards.values())
    x, y = env.world.blue_door.cur_pos
    assert not env.world.blue_door.is_open and env.world.grid.state[x, y, 2] != 0  # grid agrees


@pytest.mark.parametrize("env_id", ["SimpleDoorKey", "LavaDoorKey"])
def test_doorkey_layouts(env_id):
    lava = env_id == "LavaDoorKey"
    for seed in range(40):
        env = make(env_id)
        env.reset(seed=seed)
        world = env.world
        assert world.max_steps == 150 and world.width == world.height == 10
        types = world.grid.state[..., 0]
        doors, keys = np.argwhere(types == DOOR), np.argwhere(types == KEY)
        assert len(doors) == 1 and len(keys) == 1
        assert world.door.is_locked and world.key.color == world.door.color
        walls = np.argwhere(types == 2)
        (x0, y0), (x1, y1) = walls.min(0), walls.max(0)
        assert 5 <= x1 - x0 + 1 <= 10 and 5 <= y1 - y0 + 1 <= 10
        dx, dy = doors[0]
        on_wall = dx in (x0, x1) or dy in (y0, y1)
        corner = dx in (x0, x1) and dy in (y0, y1)
        assert on_wall and not corner
        lavas = np.argwhere(types == LAVA)
        assert len(lavas) == (1 if lava else 0)
        if lava:
            inside = {(dx + 1, dy), (dx - 1, dy), (dx, dy + 1), (dx, dy - 1)}
            assert tuple(lavas[0]) not in inside


def test_doorkey_opening_pays_and_ends():
    env = make("SimpleDoorKey")
    env.reset(seed=3)
    world = env.world
    world.agents[0].state.carrying = world.key
    world.grid.set(*world.key.cur_pos, None)
    x, y = world.door.cur_pos
    # stand inside the room in front of the door, facing it
    for d, (vx, vy) in enumerate(((1, 0), (0, 1), (-1, 0), (0, -1))):
        if world.grid.get(x - vx, y - vy) is None and 0 <= x - vx < 10 and 0 <= y - vy < 10:
            world.agents[0].state.pos, world.agents[0].state.dir = (x - vx, y - vy), d
            break
    env.step({"agent_0": int(Action.left)})
    env.step({"agent_0": int(Action.right)})
    _, rewards, terms, _, infos = env.step({"agent_0": int(Action.toggle)})
    assert terms["agent_0"] and infos["agent_0"]["success"]
    assert rewards["agent_0"] == pytest.approx(1 - 0.9 * 3 / 150)


def test_lava_ends_the_episode_with_nothing():
    env = make("LavaDoorKey")
    env.reset(seed=0)
    world = env.world
    lx, ly = np.argwhere(world.grid.state[..., 0] == LAVA)[0]
    for d, (vx, vy) in enumerate(((1, 0), (0, 1), (-1, 0), (0, -1))):
        if world.grid.get(lx - vx, ly - vy) is None:
            world.agents[0].state.pos, world.agents[0].state.dir = (lx - vx, ly - vy), d
            break
    _, rewards, terms, _, infos = env.step({"agent_0": int(Action.forward)})
    assert terms["agent_0"] and not infos["agent_0"]["success"] and rewards["agent_0"] == 0


def test_episode_ends_from_terminations_in_lockedhallway():
    """LockedHallway never marks its agents terminated; the adapter still ends the episode."""
    from llm4marl.pipeline.situation import SituationTracker

    env = make("LockedHallway-2Rooms")
    obs, _ = env.reset(seed=1)
    tracker = SituationTracker(env)
    tracker.reset(obs)
    steps = 0
    while env.agents:
        obs, _, terms, truncs, infos = env.step(
            {n: tracker.skill_action(i, tracker.oracle[i]) for i, n in enumerate(env.possible_agents)})
        tracker.update(obs)
        steps += 1
    assert all(terms.values()) and not any(truncs.values())
    assert steps < env.world.max_steps and infos["agent_0"]["success"]


def test_revisits_count_the_earlier_steps_at_the_same_cell_and_facing():
    env = make("RedBlueDoors-6x6")
    env.reset(seed=3)
    assert env.revisits().tolist() == [0, 0]
    left, right = 0, 1
    seen = []
    for _ in range(4):  # agent 0 turns on the spot back to where it started; agent 1 turns back and forth
        env.step({"agent_0": left, "agent_1": right})
        seen.append(env.revisits().tolist())
        env.step({"agent_0": left, "agent_1": left})
        seen.append(env.revisits().tolist())
    assert [s[0] for s in seen] == [0, 0, 0, 1, 1, 1, 1, 2]
    assert [s[1] for s in seen] == [0, 1, 1, 2, 2, 3, 3, 4]
    env.reset(seed=3)
    assert env.revisits().tolist() == [0, 0] and env.visits.sum() == 2  # a new episode starts afresh
