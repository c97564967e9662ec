"""Templates, reply parsing, debate lines and the teacher's arithmetic (no model needed)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from llm4marl.envs import resolve
from llm4marl.errors import UserError
from llm4marl.pipeline.prompt import (
    BUILTIN,
    FAMILY_TEMPLATES,
    MEASURED_BEST,
    debate_lines,
    load_template,
    parse_reply,
    parse_template,
    task_for,
    template_for,
)
from llm4marl.pipeline.teacher import TeacherSpec, aggregate, call_seed, softmax

OPTS = ("explore", "go to red door", "open red door", "pick up blue key", "wait")


@pytest.mark.parametrize("name", BUILTIN + FAMILY_TEMPLATES)
def test_builtin_templates_render(name):
    template = load_template(name)
    text = template.render(task_for("redbluedoors", {}), "You are agent 2. Agent 2 sees a closed red door, "
                           "and holds nothing.", 1, OPTS, debate_lines({0: (OPTS, [0.1, 0.2, 0.5, 0.1, 0.1])}, 1))
    assert "Agent 1 performs open red door.\n" in text
    assert "You are agent 2. Agent 2 sees a closed red door" in text and "$" not in text
    assert len(template.sha256) == 64
    if template.reasoning_tokens == 0:
        assert text.endswith(template.answer_cue)
    plain = template.render("T", "obs", 0, OPTS)
    assert "\n\n\n" not in plain and "performs" not in plain  # an empty debate leaves no gap


def test_auto_picks_the_template_measured_best_on_the_env_as_registered():
    def auto(env: str, **kwargs):
        spec = resolve(env)
        return template_for("auto", spec.id, spec.kwargs(**kwargs), spec.defaults)

    assert auto("LockedHallway-4Rooms") == "kshot-lockedhallway-8b"
    assert auto("LockedHallway-2Rooms") == "kshot-lockedhallway"
    assert auto("BlockedUnlockPickup") == "kshot-blockedunlockpickup"
    assert auto("LavaDoorKey") == "kshot-open-last-lava"
    assert auto("RedBlueDoors-6x6") == auto("SimpleDoorKey") == auto("LockedHallway-6Rooms") == "kshot"
    # another config of the same world was not measured: the generic examples
    assert auto("LockedHallway-4Rooms", agents=3) == auto("LockedHallway-4Rooms", room_size=7) == "kshot"
    spec = resolve("LockedHallway-4Rooms")
    assert template_for("zeroshot", spec.id, spec.defaults, spec.defaults) == "zeroshot"  # a name is itself
    for env, name in MEASURED_BEST.items():
        assert resolve(env).id == env and name in BUILTIN + FAMILY_TEMPLATES
        load_template(name)


PROMPT_FILES = sorted((Path(__file__).parents[1] / "benchmarks" / "prompts").glob("*.txt"))


@pytest.mark.parametrize("source", [*BUILTIN, *FAMILY_TEMPLATES, *PROMPT_FILES],
                         ids=lambda s: Path(s).name)
def test_worked_examples_answer_with_what_the_agent_sees_or_holds(source):
    """In every worked example (a paragraph with an observation and an answer in braces) the answer
    names an object the observation mentions -- a hand-written example that picks up a key nobody
    sees teaches the model nothing -- and every template renders."""
    template = load_template(source)
    assert "$" not in template.render("T", "obs", 0, OPTS)
    answers = 0
    for block in template.body.split("\n\n"):
        observation = next((line for line in block.splitlines() if "You are agent" in line), None)
        for option in re.findall(r"\{([a-z ]+)\}", block):
            assert observation is not None, block
            words = option.split()
            if words[0] not in ("explore", "wait"):
                assert " ".join(words[-2:]) in observation, (option, observation)
            answers += 1
    assert answers >= 1 or "You are agent" not in template.body  # a zero-shot template has none


def test_template_files_are_checked(tmp_path):
    bad = tmp_path / "t.txt"
    bad.write_text("name: x\nanswer_cue: A: {\n---\n$task $nope\nA: {")
    with pytest.raises(UserError, match=r"unknown placeholder\(s\) \$nope"):
        load_template(bad)
    bad.write_text("name: x\nanswer_cue: A: {\n---\n$observation\nB:")
    with pytest.raises(UserError, match="must end with its answer_cue"):
        load_template(bad)
    with pytest.raises(UserError, match=r"no prompt template 'missing\.txt'"):
        load_template("missing.txt")
    good = tmp_path / "g.txt"
    good.write_text("name: mine\nanswer_cue: Do: {\n---\n$task\n$observation\n$debate\nDo: {")
    template = load_template(good)
    assert template.name == "mine" and template.source == str(good)
    assert parse_template(good.read_text(), "x").sha256 == template.sha256


def test_channel_templates_are_checked(tmp_path):
    """direction: channel — the option weighed is $option and the body ends with $observation."""
    channel = load_template(Path(__file__).parents[1] / "benchmarks" / "prompts" / "kshot-channel.txt")
    assert channel.channel and not load_template("kshot").channel
    obs = "You are agent 1. Agent 1 sees a closed red door, and holds nothing."
    text = channel.render(task_for("redbluedoors", {}), obs, 0, OPTS, "Agent 2 performs explore.\n", "open red door")
    assert text.endswith("Agent 2 performs explore.\nAction: {open red door}\nObservation: " + obs)
    t = tmp_path / "t.txt"
    for body, why in (("$task\nA: {$option}\nO: $observation\nmore", "at the very end"),
                      ("$observation\nA: {$option}\nO: $observation", "once"),
                      ("$task\nO: $observation", "names the option")):
        t.write_text(f"name: c\ndirection: channel\n---\n{body}")
        with pytest.raises(UserError, match=why):
            load_template(t)
    t.write_text("name: c\ndirection: channel\nreasoning_tokens: 8\n---\nA: {$option}\nO: $observation")
    with pytest.raises(UserError, match="does not reason"):
        load_template(t)
    t.write_text("name: d\nanswer_cue: A: {\n---\n$option $observation\nA: {")
    with pytest.raises(UserError, match="only a channel template"):
        load_template(t)
    t.write_text("name: d\ndirection: sideways\n---\n$observation")
    with pytest.raises(UserError, match="choose direct or channel"):
        load_template(t)


def test_parse_reply_reads_the_first_admissible_option():
    cue = "Action: {"
    assert parse_reply("open red door}", cue, OPTS) == "open red door"
    assert parse_reply(" Go to the Red Door, pick up blue key}", cue, OPTS) == "go to red door"
    assert parse_reply("fly away, pickup blue key}", cue, OPTS) == "pick up blue key"
    assert parse_reply("toggle red door}", cue, OPTS) == "open red door"
    assert parse_reply("dance}", cue, OPTS) is None
    assert parse_reply("", cue, OPTS) is None
    cot = "agent 1 sees a key.\n- What agent 1 should do: go.\n- Agent 1 Actions: {pick up blue key, explore}"
    assert parse_reply(cot, "Actions: {", OPTS) == "pick up blue key"


def test_softmax_and_aggregate():
    p = softmax(np.array([0.0, np.log(3.0)]))
    assert p == pytest.approx([0.25, 0.75])
    rounds = [[0.2, 0.8], [0.6, 0.4]]
    assert aggregate(rounds, "last") == [0.6, 0.4]
    assert aggregate(rounds, "mean") == pytest.approx([0.4, 0.6])
    with pytest.raises(UserError, match="unknown --aggregate 'vote'"):
        aggregate(rounds, "vote")


def test_teacher_id_changes_with_every_setting():
    base = TeacherSpec("m.gguf", "a" * 64, "kshot", "b" * 64)
    ids = {base.teacher_id, TeacherSpec("m.gguf", "a" * 64, "kshot", "b" * 64, rounds=1).teacher_id,
           TeacherSpec("m.gguf", "a" * 64, "kshot", "c" * 64).teacher_id,
           TeacherSpec("m.gguf", "a" * 64, "kshot", "b" * 64, mode="sample").teacher_id,
           TeacherSpec("m.gguf", "a" * 64, "kshot", "b" * 64, batch_options=True).teacher_id,
           TeacherSpec("m.gguf", "a" * 64, "kshot", "b" * 64, calibrate="na").teacher_id,
           TeacherSpec("m.gguf", "a" * 64, "kshot", "b" * 64, calibrate="premise").teacher_id,
           TeacherSpec("m.gguf", "a" * 64, "kshot", "b" * 64, debate="plans").teacher_id,
           TeacherSpec("m.gguf", "a" * 64, "kshot", "b" * 64, debate="distribution").teacher_id,
           TeacherSpec("m.gguf", "a" * 64, "kshot", "b" * 64, debate="conflicts").teacher_id}
    assert len(ids) == 10 and all(len(i) == 12 for i in ids)
    assert TeacherSpec("m.gguf", "a" * 64, "kshot", "b" * 64, debate="performs").teacher_id == base.teacher_id
    with pytest.raises(UserError, match="unknown --debate 'argue'"):
        TeacherSpec("m.gguf", "a" * 64, "kshot", "b" * 64, debate="argue").check()
    with pytest.raises(UserError, match="unknown --calibrate 'pmi'"):
        TeacherSpec("m.gguf", "a" * 64, "kshot", "b" * 64, calibrate="pmi").check()
    assert call_seed(0, "ab", 0, 1, 2) == call_seed(0, "ab", 0, 1, 2) != call_seed(0, "ab", 1, 1, 2)


def test_teacher_ids_of_shared_datasets_stay_valid():
    """A setting added to TeacherSpec must not change the id of labels made before it existed: the
    published datasets' manifests rebuild their own ids."""
    root = Path(__file__).resolve().parents[1] / "docs" / "results" / "datasets"
    manifests = sorted(root.glob("*/*/manifest.json"))
    assert manifests
    keys = set(TeacherSpec.__dataclass_fields__)
    for path in manifests:
        for tid, entry in json.loads(path.read_text())["teachers"].items():
            assert TeacherSpec(**{k: v for k, v in entry.items() if k in keys}).teacher_id == tid, path


def test_agreement_on_a_hand_made_case():
    from llm4marl.pipeline.quality import Target, agreement, baselines

    targets = {("a", 0): Target("open red door", 0.75, 4), ("a", 1): Target("explore", 1.0, 4),
               ("b", 0): Target("wait", 1.0, 2)}
    teacher = {("a", 0): (("explore", "open red door"), [0.4, 0.6]),   # right, p = 0.6
               ("a", 1): (("explore", "wait"), [0.5, 0.5]),            # tie: the first listed wins, right
               ("b", 0): (("explore", "wait"), [0.9, 0.1])}            # wrong, p = 0.1
    result = agreement(teacher, targets)
    assert result.top1 == pytest.approx(2 / 3) and result.mean_p == pytest.approx((0.6 + 0.5 + 0.1) / 3)
    options = {k: v[0] for k, v in teacher.items()}
    base = baselines(options, targets, list(teacher))
    assert base["always explore"].top1 == pytest.approx(1 / 3)
    assert base["uniform"].mean_p == pytest.approx(0.5) and base["uniform"].top1 == pytest.approx(0.5)
    assert base["text-only ceiling"].top1 == pytest.approx((0.75 + 1 + 1) / 3)


def test_local_targets_replay_a_dataset(tmp_path: Path):
    import duckdb

    from llm4marl.datasets.store import Dataset
    from llm4marl.pipeline.collect import CollectConfig, collect
    from llm4marl.pipeline.quality import local_targets, oracle_targets, step_agreement

    collect(CollectConfig(env="RedBlueDoors-6x6", out=tmp_path / "d", episodes=6, policy="skills", seed=4))
    ds = Dataset.open(tmp_path / "d")
    local, full = local_targets(ds), oracle_targets(ds)
    assert local.keys() == full.keys()
    assert all(t.share == 1.0 for t in local.values())  # one option per (context, agent): it reads the text's facts
    assert any(local[k].option != full[k].option for k in local)  # RedBlueDoors: the two choosers differ
    perfect = {k: ((t.option, "wait"), [1.0, 0.0]) for k, t in local.items()}  # the local chooser as a teacher
    assert step_agreement(perfect, ds, local).top1 == 1.0
    assert step_agreement(perfect, ds).top1 < 1.0  # against each row's full-state option
    glob = ds.sql_glob("observations")
    first = duckdb.sql(f"select context_id, options from read_parquet({glob}) where step = 0 and agent = 1"
                       ).fetchall()
    for cid, options in first:  # at the start nobody has seen a door open: agent 1 heads for the red door
        assert local[(cid, 1)].option in ("go to red door", "explore") and local[(cid, 1)].option in options


def test_debate_lines_say_the_others_choices_in_three_styles():
    said = {0: (OPTS, [0.05, 0.25, 0.6, 0.0, 0.1]), 1: (("explore", "wait"), [0.5, 0.5]), 2: (("wait",), [1.0])}
    assert debate_lines(said, 1) == "Agent 1 performs open red door.\nAgent 3 performs wait.\n"
    assert debate_lines(said, 0, "plans") == "Agent 2 is going to explore.\nAgent 3 is going to wait.\n"
    assert debate_lines(said, 2, "plans") == ("Agent 1 is going to open the red door.\n"
                                              "Agent 2 is going to explore.\n")  # ties: the first option
    assert debate_lines(said, 1, "distribution") == (
        "Agent 1 is likely to open the red door (60 %), go to the red door (30 %) or wait (10 %).\n"
        "Agent 3 is likely to wait (100 %).\n")
    assert debate_lines({0: (OPTS, [0.2] * 5)}, 1, "distribution") == (
        "Agent 1 is likely to explore (20 %), go to the red door (20 %) or open the red door (20 %).\n")
    assert debate_lines(said, 0, "plans") != debate_lines(said, 0)
    with pytest.raises(UserError, match="unknown --debate"):
        debate_lines(said, 0, "argue")


def test_conflicts_tell_only_the_less_sure_claimant_of_an_errand():
    red = (OPTS, [0.1, 0.1, 0.6, 0.1, 0.1])      # favourite: open red door, p 0.6
    surer = (OPTS, [0.1, 0.0, 0.8, 0.0, 0.1])    # the same errand, p 0.8
    said = {0: red, 1: surer, 2: (OPTS, [0.0, 0.0, 0.7, 0.3, 0.0])}
    assert debate_lines(said, 0, "conflicts") == ("Agent 2 is going to open the red door.\n"
                                                  "Agent 3 is going to open the red door.\n")
    assert debate_lines(said, 2, "conflicts") == "Agent 2 is going to open the red door.\n"
    assert debate_lines(said, 1, "conflicts") == ""  # the surest keeps its errand: nothing to tell it
    assert debate_lines({0: red, 1: red}, 1, "conflicts") == "Agent 1 is going to open the red door.\n"
    assert debate_lines({0: red, 1: red}, 0, "conflicts") == ""  # a tie: the lower index keeps it
    explorers = (OPTS, [0.9, 0.0, 0.1, 0.0, 0.0])
    assert debate_lines({0: explorers, 1: explorers}, 1, "conflicts") == ""  # explore and wait are no errand
    other = (OPTS, [0.1, 0.0, 0.0, 0.8, 0.1])
    assert debate_lines({0: red, 1: other}, 0, "conflicts") == ""  # different errands


def test_conflicts_ask_again_only_the_agents_told_something():
    """--debate conflicts: round 2 asks only the less sure claimant of an errand, with the other's plan and
    over its other options; every other agent's round-1 distribution stands unasked, counted as reused."""
    from llm4marl.pipeline.teacher import Answer, label_in_rounds

    spec = TeacherSpec("m.gguf", "a" * 64, "kshot", "b" * 64, debate="conflicts")
    first = {0: [0.1, 0.1, 0.6, 0.1, 0.1], 1: [0.1, 0.0, 0.8, 0.0, 0.1], 2: [0.7, 0.0, 0.1, 0.1, 0.1]}
    asked = []

    def answer_all(asks):
        asked.extend(asks)
        return [Answer(first[a.agent] if a.round == 1 else [0.0, 0.5, 0.0, 0.5], True, []) for a in asks]

    items = [("c", [f"You are agent {i + 1}. Agent {i + 1} sees a closed red door." for i in range(3)], [OPTS] * 3)]
    out = label_in_rounds(spec, items, answer_all, {})[0]
    again = [a for a in asked if a.round == 2]
    assert [(a.agent, a.debate) for a in again] == [(0, "Agent 2 is going to open the red door.\n")]
    assert again[0].options == ("explore", "go to red door", "pick up blue key", "wait")  # the rest of its options
    by = {(lab.agent, lab.round): lab.probs for lab in out.labels}
    assert by[(0, 2)] == [0.0, 0.5, 0.0, 0.0, 0.5]             # told, asked again; the claimed errand 0
    assert by[(1, 2)] == first[1] and by[(2, 2)] == first[2]   # nothing to tell: as in round 1
    assert out.reused == 2 and len(out.labels) == 6


def test_template_ensembles_average_probabilities_or_log_probabilities() -> None:
    import importlib.util

    path = Path(__file__).parents[1] / "benchmarks" / "teacher_ensemble.py"
    spec = importlib.util.spec_from_file_location("teacher_ensemble", path)
    ens = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ens)
    options = ("explore", "wait")
    a = {("c", 0): (options, [0.9, 0.1]), ("c", 1): (options, [0.5, 0.5])}
    b = {("c", 0): (options, [0.1, 0.9]), ("d", 0): (options, [0.2, 0.8])}
    mean = ens.combine([a, b], "mean")
    assert list(mean) == [("c", 0)]  # only the pairs both have
    assert mean[("c", 0)][1] == pytest.approx([0.5, 0.5])
    geo = ens.combine([a, {("c", 0): (options, [0.5, 0.5])}], "geo")  # sqrt(.45) : sqrt(.05) = 3 : 1
    assert geo[("c", 0)][1] == pytest.approx([0.75, 0.25])
    with pytest.raises(SystemExit, match="other options"):
        ens.combine([a, {("c", 0): (("explore", "go to key"), [0.5, 0.5])}], "mean")
