"""Stage two with the real embedded model (Gemma 3 270M through llama.cpp) on small data."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import duckdb
import numpy as np
import pytest

from llm4marl.datasets.format import MANIFEST
from llm4marl.datasets.store import Dataset
from llm4marl.errors import UserError
from llm4marl.pipeline.collect import CollectConfig, collect
from llm4marl.pipeline.label import LabelConfig, distinct_contexts, label, teacher_distributions
from llm4marl.pipeline.prompt import load_template, task_for
from llm4marl.pipeline.teacher import Teacher, TeacherSpec


def _copy(src: Path, tmp_path: Path, name: str = "d") -> Path:
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


def _labels(data: Path) -> list[tuple]:
    return duckdb.sql(f"""select context_id, agent, round, options, probs, choice from '{data}/labels/*.parquet'
                          order by context_id, agent, round""").fetchall()


def test_score_equals_a_naive_evaluation(llm):
    template = load_template("kshot")
    options = ("explore", "go to red door", "open red door", "wait")
    prompt = template.render(task_for("redbluedoors", {}), "You are agent 1. Agent 1 sees a closed red door and "
                             "agent 2, and holds nothing.", 0, options)
    scores = llm.score(prompt, [o + "}" for o in options])
    naive = [llm.naive_score(prompt, o + "}") for o in options]
    assert np.max(np.abs(np.array(scores.logprobs) - np.array(naive))) < 1e-3
    assert scores.evaluated_tokens < scores.prompt_tokens + sum(scores.lengths)  # the prefix was shared
    again = llm.score(prompt, [o + "}" for o in options])
    assert again.logprobs == scores.logprobs  # nothing depends on what was evaluated before


def test_batch_options_scores_side_by_side(llm, monkeypatch):
    """--batch-options decodes the options as sequences of one batch: the same tokens evaluated,
    llama.cpp's batching noise apart the same scores, reproducible whatever was evaluated before;
    and the rollback's scores are unchanged by the multi-sequence context it needs."""
    import llm4marl.pipeline.backends as backends

    template = load_template("kshot")
    options = ("explore", "go to red door", "open red door", "pick up blue key", "drop red key", "wait")
    prompt = template.render(task_for("redbluedoors", {}), "You are agent 1. Agent 1 sees a closed red door and "
                             "agent 2, and holds nothing.", 0, options)
    conts = [o + "}" for o in options]
    rollback = llm.score(prompt, conts)
    side = llm.score(prompt, conts, batch_options=True)
    assert side.evaluated_tokens == rollback.evaluated_tokens and side.lengths == rollback.lengths
    assert np.max(np.abs(np.array(side.logprobs) - np.array(rollback.logprobs))) < 0.3
    assert np.argmax(side.logprobs) == np.argmax(rollback.logprobs)
    llm.score(prompt[:-40], conts[:2], batch_options=True)  # something else in the cache
    assert llm.score(prompt, conts, batch_options=True).logprobs == side.logprobs
    assert llm.score(prompt, conts).logprobs == rollback.logprobs
    monkeypatch.setattr(backends, "MAX_SEQUENCES", 3)  # two options per batch: three batches
    grouped = llm.score(prompt, conts, batch_options=True)
    assert grouped.evaluated_tokens == rollback.evaluated_tokens
    assert np.max(np.abs(np.array(grouped.logprobs) - np.array(rollback.logprobs))) < 0.3


def test_a_kept_header_is_decoded_once_and_changes_no_score(llm, monkeypatch):
    """The template's fixed part (task and worked examples) is evaluated as a part of its own and its
    cells kept: a prompt after another with the same header decodes only its own tokens, and every
    score is the one-part evaluation's to the bit, whatever came before (another header, a
    generation, options side by side, which never use the kept cells: there they would move)."""
    import llm4marl.pipeline.backends as backends

    template = load_template("kshot")
    task = task_for("redbluedoors", {})
    header = template.header(task)
    assert header.startswith(task) and header.endswith("Observation: ") and "$" not in header
    assert header.count("Action: {") == 4  # the four worked examples, nothing of the situation
    options = ("explore", "go to red door", "open red door", "pick up blue key", "wait")
    conts = [o + "}" for o in options]
    p1 = template.render(task, "You are agent 1. Agent 1 sees a closed red door and agent 2, and holds nothing.",
                         0, options)
    p2 = template.render(task, "You are agent 2. Agent 2 sees a blue key, and holds nothing.", 1, options)
    assert p1.startswith(header) and p2.startswith(header)
    head, t1 = llm.tokenize(header), llm.tokenize(p1)
    keep = next(i for i, (a, b) in enumerate(zip([*head, -1], t1, strict=False)) if a != b)
    assert keep >= len(head) - 1 > 100

    one_part = llm.score(p1, conts)
    llm.score("Something else {", ["x}"])  # the cache holds no header
    cold = llm.score(p1, conts, header=header)
    assert cold.logprobs == one_part.logprobs and cold.evaluated_tokens == one_part.evaluated_tokens
    llm.score(p2, conts, header=header)
    warm = llm.score(p1, conts, header=header)
    assert warm.logprobs == one_part.logprobs
    assert warm.evaluated_tokens == one_part.evaluated_tokens - keep  # the header came from the cache
    llm.score(p2, conts, header=task)  # another header in the cache
    assert llm.score(p1, conts, header=header).logprobs == one_part.logprobs
    llm.generate(p2, 2, 0.0, [0], ["}"])  # a generation clears the cache
    assert llm.score(p1, conts, header=header).logprobs == one_part.logprobs
    side = llm.score(p1, conts, batch_options=True)
    assert llm.score(p1, conts, batch_options=True, header=header).logprobs == side.logprobs
    assert llm.score(p1, conts, header=header).logprobs == one_part.logprobs

    # a part of fewer than MIN_PART tokens would change the numbers (measured: up to 0.9 nats), so no split there
    short = llm.tokenize(p1)[:keep + 3]
    pair = [short, short + t1[keep + 3:keep + 4]]  # three tokens after the header, then one scored
    whole = llm.prompt_logprobs(pair)[1]
    assert llm.prompt_logprobs(pair, header=head)[1] == whole
    monkeypatch.setattr(backends, "MIN_PART", 1)
    assert llm.prompt_logprobs(pair, header=head)[1] != whole  # the guard is what keeps them equal


def test_labels_do_not_depend_on_the_kept_header(tiny, tmp_path, llm, monkeypatch):
    """A label run keeps the template's header cached across its situations; its labels are the
    ones of a run that evaluates every prompt from an empty cache, to the bit."""
    kept, fresh = _copy(tiny, tmp_path, "kept"), _copy(tiny, tmp_path, "fresh")
    one = label(LabelConfig(data=kept, rounds=2), backend=llm)
    monkeypatch.setattr(llm, "keep_header", False)
    other = label(LabelConfig(data=fresh, rounds=2), backend=llm)
    assert one.teacher_id == other.teacher_id and one.contexts_total > 3
    assert _labels(kept) == _labels(fresh)


def test_calibrated_scores_subtract_the_content_free_prompt(llm):
    """--calibrate: each option's (length-normalised) value minus its value on the same prompt with
    a content-free observation, before the softmax; the content-free prompt is scored once per
    (agent, options, debate)."""
    from llm4marl.pipeline.teacher import Ask, softmax

    template, task = load_template("kshot"), task_for("redbluedoors", {})
    options = ("explore", "go to red door", "open red door", "wait")
    seen = "You are agent 1. Agent 1 sees a closed red door and agent 2, and holds nothing."
    calls = []

    class Counting:
        def __getattr__(self, name):
            return getattr(llm, name)

        def score(self, prefix, continuations, batch_options=False, header=""):
            calls.append(prefix)
            return llm.score(prefix, continuations, batch_options, header)

    for free, calibrate in (("N/A", "na"), ("You are agent 1.", "premise")):
        spec = TeacherSpec(llm.name, llm.sha256, "kshot", template.sha256, rounds=1, length_norm=True,
                           calibrate=calibrate)
        teacher = Teacher(Counting(), template, spec, task)
        calls.clear()
        got = teacher.answer(Ask("c", 0, 1, seen, options, "")).probs
        again = teacher.answer(Ask("d", 0, 1, seen.replace("closed", "open"), options, "")).probs
        assert len(calls) == 3  # two prompts and one content-free prompt for both
        values = []
        for observation in (seen, free):
            s = llm.score(template.render(task, observation, 0, options, ""), [o + "}" for o in options])
            values.append(np.array(s.logprobs) / np.array(s.lengths))
        assert np.allclose(got, softmax(values[0] - values[1]), atol=1e-12) and not np.allclose(got, again)
        assert not np.allclose(got, softmax(values[0]), atol=1e-3)  # it changed something
    cot = load_template("cot")
    with pytest.raises(UserError, match="--calibrate needs a template without reasoning"):
        Teacher(llm, cot, TeacherSpec(llm.name, llm.sha256, "cot", cot.sha256, calibrate="na"), task)


def test_a_channel_template_scores_the_observation_after_each_option(llm):
    """direction: channel — option k's value is log P(observation | the prompt with option k), the
    prompt without the observation scored once per (agent, options, debate); checked against scoring
    each option's whole prompt on its own."""
    from llm4marl.pipeline.teacher import Ask, softmax

    template = load_template(Path(__file__).parents[1] / "benchmarks" / "prompts" / "kshot-channel.txt")
    task = task_for("redbluedoors", {})
    options = ("explore", "go to red door", "open red door", "wait")
    seen = "You are agent 1. Agent 1 sees a closed red door and agent 2, and holds nothing."
    calls = []

    class Counting:
        def __getattr__(self, name):
            return getattr(llm, name)

        def score(self, prefix, continuations, batch_options=False, header=""):
            calls.append(prefix)
            return llm.score(prefix, continuations, batch_options, header)

    spec = TeacherSpec(llm.name, llm.sha256, template.name, template.sha256, rounds=1)
    teacher = Teacher(Counting(), template, spec, task)
    got = teacher.answer(Ask("c", 0, 1, seen, options, "")).probs
    again = teacher.answer(Ask("d", 0, 1, seen.replace("agent 2", "a blue door"), options, ""))
    assert len(calls) == 3  # two observations and, once for both, the prompt without one
    reference = []
    for o in options:
        head = template.render(task, seen, 0, options, "", o)[: -len(seen)].rstrip()
        reference.append(llm.score(head, [" " + seen]).logprobs[0])
    assert np.allclose(got, softmax(np.array(reference)), atol=0.02)  # llama.cpp's batch-shape noise only
    assert not np.allclose(got, again.probs, atol=1e-3)
    assert again.calls[0].prompt.endswith("Action: {explore}\nObservation: " + seen.replace("agent 2", "a blue door"))
    with pytest.raises(UserError, match="channel template"):
        Teacher(llm, template, TeacherSpec(llm.name, llm.sha256, template.name, template.sha256, mode="sample"),
                task)
    with pytest.raises(UserError, match="channel template"):
        Teacher(llm, template, TeacherSpec(llm.name, llm.sha256, template.name, template.sha256, calibrate="na"),
                task)


def test_label_a_small_dataset(tiny, tmp_path, llm):
    data = _copy(tiny, tmp_path)
    result = label(LabelConfig(data=data, rounds=2), backend=llm)
    contexts = distinct_contexts(Dataset.open(data))
    assert result.contexts_labelled == len(contexts) == result.contexts_total
    rows = _labels(data)
    assert len(rows) == sum(len(texts) for texts, _ in contexts.values()) * 2
    for cid, agent, round_, options, probs, choice in rows:
        assert tuple(options) == contexts[cid][1][agent]  # only admissible options get mass
        assert abs(sum(probs) - 1) < 1e-6 and min(probs) >= 0
        assert choice == options[int(np.argmax(probs))] and round_ in (1, 2)
    calls = duckdb.sql(f"""select count(*), min(prompt_tokens), count(distinct prompt)
                           from '{data}/transcripts/*.parquet'""").fetchall()[0]
    assert calls[0] == result.llm_calls == len(rows) - result.reused and calls[1] > 50
    assert calls[2] == calls[0]  # no prompt is asked twice
    # round 2 prompts carry the other agent's round-1 choice
    debate = duckdb.sql(f"""select prompt from '{data}/transcripts/*.parquet' where round = 2 and agent = 0
                            limit 1""").fetchall()[0][0]
    assert "Agent 2 performs " in debate
    manifest = json.loads((data / MANIFEST).read_text())
    (teacher,) = manifest["teachers"].values()
    assert teacher["prompt_sha256"] == load_template("kshot").sha256 and teacher["rounds"] == 2
    assert manifest["counts"]["labels_per_teacher"][result.teacher_id]["contexts"] == len(contexts)
    # a rerun asks nothing
    again = label(LabelConfig(data=data, rounds=2), backend=llm)
    assert again.llm_calls == 0 and again.contexts_labelled == 0 and again.contexts_done_before == len(contexts)
    # the same seed gives the same labels, in another copy
    other = _copy(tiny, tmp_path, "e")
    label(LabelConfig(data=other, rounds=2), backend=llm)
    assert _labels(other) == rows
    # the teacher the trainer reads: the last round by default, or the mean
    dataset = Dataset.open(data)
    last, mean = teacher_distributions(dataset), teacher_distributions(dataset, how="mean")
    cid, agent = next(iter(last))
    r1, r2 = [r[4] for r in rows if r[0] == cid and r[1] == agent]
    assert last[(cid, agent)][1] == pytest.approx(r2) and mean[(cid, agent)][1] == pytest.approx(
        (np.array(r1) + np.array(r2)) / 2)


def test_reused_answers_are_the_answers(small_dataset, tmp_path, llm):
    """A situation whose agents' prompts were all asked before gets exactly what asking again gives;
    a resumed run asks no prompt the first run asked."""
    data = _copy(small_dataset, tmp_path, "reuse")
    first = label(LabelConfig(data=data, rounds=2, limit=6), backend=llm)
    second = label(LabelConfig(data=data, rounds=2, limit=14), backend=llm)
    assert first.reused + second.reused > 0
    calls = f"'{data}/transcripts/*.parquet'"
    n, distinct = duckdb.sql(f"select count(*), count(distinct prompt) from {calls}").fetchall()[0]
    assert n == distinct == first.llm_calls + second.llm_calls
    asked = {c for (c,) in duckdb.sql(f"select context_id from {calls}").fetchall()}
    contexts = distinct_contexts(Dataset.open(data))
    stored = {(r[0], r[1], r[2]): r[4] for r in _labels(data)}
    reused = [cid for cid in {k[0] for k in stored} if cid not in asked]
    assert reused
    fresh = Teacher(llm, load_template("kshot"), TeacherSpec(**{
        k: v for k, v in next(iter(Dataset.open(data).manifest["teachers"].values())).items()
        if k in TeacherSpec.__dataclass_fields__}), task_for("redbluedoors", {}))
    for cid in reused[:2]:
        for lab in fresh.label(cid, *contexts[cid]).labels:
            assert lab.probs == pytest.approx(stored[(cid, lab.agent, lab.round)], abs=1e-6)


def test_sample_mode_is_seeded(tiny, tmp_path, llm):
    runs = []
    for name, seed in (("a", 1), ("b", 1), ("c", 2)):
        data = _copy(tiny, tmp_path, name)
        result = label(LabelConfig(data=data, mode="sample", samples=3, rounds=1, seed=seed, limit=2), backend=llm)
        assert result.contexts_labelled == 2
        runs.append(_labels(data))
        # the probabilities are the frequencies of the valid replies (at most 3: invalid ones are retried,
        # a few times), uniform where none was valid
        votes: dict[tuple, list[str]] = {}
        for cid, agent, round_, parsed in duckdb.sql(f"""select context_id, agent, round, parsed
                from '{data}/transcripts/*.parquet' where parsed is not null""").fetchall():
            votes.setdefault((cid, agent, round_), []).append(parsed)
        for cid, agent, round_, options, probs, _choice in runs[-1]:
            got = votes.get((cid, agent, round_), [])
            assert len(got) <= 3
            expected = [got.count(o) / len(got) for o in options] if got else [1 / len(options)] * len(options)
            assert probs == pytest.approx(expected, abs=1e-9)
    assert runs[0] == runs[1]
    replies = duckdb.sql(f"select count(*), count(parsed) from '{tmp_path}/a/transcripts/*.parquet'").fetchall()[0]
    assert replies[0] >= 2 * 2 * 3  # at least samples x agents x contexts calls, more with retries


def test_a_limited_run_labels_the_most_visited_contexts(small_dataset, tmp_path, llm):
    data = _copy(small_dataset, tmp_path, "limited")
    visits = dict(duckdb.sql(f"""select context_id, count(*) from '{data}/observations/*.parquet'
                                 group by 1""").fetchall())
    assert list(distinct_contexts(Dataset.open(data))) == sorted(visits, key=lambda c: (-visits[c], c))
    label(LabelConfig(data=data, rounds=1, limit=3), backend=llm)
    got = {row[0] for row in duckdb.sql(f"select distinct context_id from '{data}/labels/*.parquet'").fetchall()}
    assert got == set(sorted(visits, key=lambda c: (-visits[c], c))[:3])


def test_shards_are_disjoint_and_complete(tiny, tmp_path, llm):
    data = _copy(tiny, tmp_path)
    first = label(LabelConfig(data=data, rounds=1, shard=(0, 2)), backend=llm)
    second = label(LabelConfig(data=data, rounds=1, shard=(1, 2)), backend=llm)
    assert first.teacher_id == second.teacher_id
    every = set(distinct_contexts(Dataset.open(data)))
    ids = duckdb.sql(f"select context_id, count(*) from '{data}/labels/*.parquet' group by 1").fetchall()
    assert {c for c, _ in ids} == every and first.contexts_total + second.contexts_total == len(every)
    assert first.contexts_total > 0 and second.contexts_total > 0
    counts = {n for _, n in ids}
    assert len(counts) <= 2  # one row per agent: 1 or 2 agents, never a duplicate batch


_CHILD = """
import sys
from pathlib import Path
from llm4marl.pipeline.label import LabelConfig, label
label(LabelConfig(data=Path(sys.argv[1]), rounds=1, batch_contexts=1))
"""


def test_kill_during_label_then_resume(tmp_path, llm):
    data = tmp_path / "d"
    collect(CollectConfig(env="SimpleDoorKey", out=data, episodes=6, policy="skills", seed=1))
    total = len(distinct_contexts(Dataset.open(data)))
    assert total >= 5
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(data)], stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while time.time() < deadline and len(list((data / "labels").glob("part-*.parquet"))) < 2:
        time.sleep(0.1)
    os.kill(child.pid, signal.SIGKILL)
    child.wait(timeout=30)
    done = len(duckdb.sql(f"select distinct context_id from '{data}/labels/*.parquet'").fetchall())
    assert 0 < done < total
    result = label(LabelConfig(data=data, rounds=1, batch_contexts=1), backend=llm)
    assert result.contexts_done_before == done and result.contexts_labelled == total - done
    n, distinct = duckdb.sql(f"""select count(*), count(distinct (context_id, agent, round))
                                 from '{data}/labels/*.parquet'""").fetchall()[0]
    assert n == distinct
    assert len(duckdb.sql(f"select distinct context_id from '{data}/labels/*.parquet'").fetchall()) == total
    # every transcript belongs to a landed label batch
    labels = {p.name for p in (data / "labels").glob("part-*.parquet")}
    assert {p.name for p in (data / "transcripts").glob("part-*.parquet")} <= labels


def test_http_backend_against_a_real_server(tiny, tmp_path, server):
    data = _copy(tiny, tmp_path)
    result = label(LabelConfig(data=data, backend="openai", base_url=server, mode="sample", samples=2,
                               rounds=1, limit=2, max_retries=1))
    assert result.contexts_labelled == 2 and result.llm_calls >= 2 * 2
    for *_, probs, _ in _labels(data):
        assert abs(sum(probs) - 1) < 1e-6
    teacher = next(iter(Dataset.open(data).manifest["teachers"].values()))
    assert teacher["model"].endswith(".gguf") and teacher["mode"] == "sample"


def test_bad_inputs_are_clear_errors(tiny, tmp_path, llm):
    with pytest.raises(UserError, match="no dataset at"):
        label(LabelConfig(data=tmp_path / "missing"))
    with pytest.raises(UserError, match=r"model file .* does not exist"):
        label(LabelConfig(data=_copy(tiny, tmp_path, "a"), model=tmp_path / "nope.gguf"))
    fake = tmp_path / "fake.gguf"
    fake.write_bytes(b"PK\x03\x04 not a model")
    with pytest.raises(UserError, match="is not a GGUF model"):
        label(LabelConfig(data=_copy(tiny, tmp_path, "b"), model=fake))
    long = tmp_path / "long.txt"
    long.write_text("name: long\nanswer_cue: Action: {\n---\n" + "$task\n" * 200 + "$observation\nAction: {")
    with pytest.raises(UserError, match="more than the model's context window of 512"):
        label(LabelConfig(data=_copy(tiny, tmp_path, "c"), prompt=str(long), n_ctx=512))
    with pytest.raises(UserError, match="--shard must be i/n"):
        label(LabelConfig(data=tiny, shard=(2, 2)))
    other = _copy(tiny, tmp_path, "v")
    manifest = json.loads((other / MANIFEST).read_text())
    (other / MANIFEST).write_text(json.dumps({**manifest, "schema_version": 2}))
    with pytest.raises(UserError, match="schema version 2"):
        label(LabelConfig(data=other))
    corrupt = _copy(tiny, tmp_path, "x")
    bad_part = corrupt / "observations" / "part-skills-s9-e000000-000001.parquet"
    bad_part.write_bytes(b"garbage")
    with pytest.raises(UserError, match=f"part {bad_part} is corrupt"):
        label(LabelConfig(data=corrupt))


def test_debate_in_plans_and_distributions_is_stored_and_reused(tiny, tmp_path, llm):
    """--debate plans | distribution: round 2 prompts say the others' round-1 choice as a plan, or
    their distribution; each is a teacher of its own; and every prompt a label run asked is rebuilt
    from the store (what a resumed run or a refresh reuses) without asking the LLM again."""
    from llm4marl.pipeline.label import make_spec, stored_answers
    from llm4marl.pipeline.teacher import label_in_rounds

    contexts = distinct_contexts(Dataset.open(tiny))
    ids = set()
    for style, said in (("plans", "Agent 2 is going to "), ("distribution", "Agent 2 is likely to ")):
        data = _copy(tiny, tmp_path, style)
        result = label(LabelConfig(data=data, rounds=2, debate=style), backend=llm)
        ids.add(result.teacher_id)
        prompts = [p for (p,) in duckdb.sql(f"""select prompt from '{data}/transcripts/*.parquet'
                                                where round = 2 and agent = 0""").fetchall()]
        assert prompts and all(said in p for p in prompts) and not any("performs" in p for p in prompts)
        if style == "distribution":
            assert all(" %)" in p for p in prompts)
        dataset = Dataset.open(data)
        template = load_template("kshot")
        spec = make_spec(LabelConfig(data=data, rounds=2, debate=style), template, llm.name, llm.sha256)
        assert spec.teacher_id == result.teacher_id
        memory = stored_answers(dataset, spec)

        def ask_nothing(asks):
            assert not asks, f"asked the LLM again: {asks[0]}"
            return []

        items = [(cid, list(texts), [tuple(o) for o in opts]) for cid, (texts, opts) in contexts.items()]
        again = label_in_rounds(spec, items, ask_nothing, memory)
        rebuilt = sorted((c.context_id, lab.agent, lab.round, list(lab.probs)) for c in again for lab in c.labels)
        assert rebuilt == [(cid, a, r, list(probs)) for cid, a, r, _, probs, _ in _labels(data)]
    assert len(ids) == 2


def test_debate_on_conflicts_asks_only_the_less_sure_claimant_and_is_rebuilt_from_the_store(tiny, tmp_path, llm):
    """--debate conflicts with the real model on RedBlueDoors (both agents mostly want the red door): every
    round-2 label is its round-1 one, or that of an agent told a surer agent's plan and asked over its
    other options (the claimed errand at 0); a resume rebuilds every answer without asking again."""
    from llm4marl.pipeline.label import make_spec, stored_answers
    from llm4marl.pipeline.teacher import label_in_rounds

    data = _copy(tiny, tmp_path, "conflicts")
    label(LabelConfig(data=data, rounds=2, debate="conflicts"), backend=llm)
    rows = {(cid, a, r): (options, probs) for cid, a, r, options, probs, _ in _labels(data)}
    told = [(cid, a) for (cid, a, r) in rows if r == 2 and rows[(cid, a, 2)][1] != rows[(cid, a, 1)][1]]
    assert told, "no conflict in RedBlueDoors' situations: the test no longer tests anything"
    for cid, a in told:
        options, first = rows[(cid, a, 1)]
        favourite = options[int(np.argmax(first))]
        assert rows[(cid, a, 2)][1][list(options).index(favourite)] == 0.0
    prompts = [p for (p,) in duckdb.sql(f"select prompt from '{data}/transcripts/*.parquet' where round = 2"
                                        ).fetchall()]
    assert len(prompts) <= len(told) and all("is going to" in p for p in prompts)
    spec = make_spec(LabelConfig(data=data, rounds=2, debate="conflicts"), load_template("kshot"), llm.name, llm.sha256)
    contexts = distinct_contexts(Dataset.open(data))
    items = [(cid, list(texts), [tuple(o) for o in opts]) for cid, (texts, opts) in contexts.items()]

    def ask_nothing(asks):
        assert not asks, f"asked the LLM again: {asks[0]}"
        return []

    again = label_in_rounds(spec, items, ask_nothing, stored_answers(Dataset.open(data), spec))
    assert sorted((c.context_id, lab.agent, lab.round, list(lab.probs)) for c in again for lab in c.labels) == \
        sorted((cid, a, r, list(probs)) for (cid, a, r), (_, probs) in rows.items())


def test_each_labels_part_names_the_build_that_scored_it_and_another_build_is_said(
        tiny: Path, llm, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture):
    """Scores agree to the bit on one llama.cpp build and CPU only (docs/results.md, "Where labels
    differ"): each labels part records what scored it, the card shows it, and labelling more of a teacher
    on another build warns, naming both."""
    from llm4marl.datasets.card import builds, render_card
    from llm4marl.pipeline.backends import llama_build

    here = llama_build()
    assert here.startswith("llama-cpp-python ") and "CPU" in here
    data = _copy(tiny, tmp_path)
    first = label(LabelConfig(data=data, rounds=1, limit=1), backend=llm)
    manifest = Dataset.open(data).manifest
    assert builds(manifest, first.teacher_id) == {here: 1}
    assert here in render_card(manifest)
    monkeypatch.setattr(llm, "build", "another build")
    with caplog.at_level("WARNING", logger="llm4marl"):
        label(LabelConfig(data=data, rounds=1, limit=2), backend=llm)
    said = " ".join(r.getMessage() for r in caplog.records)
    assert "labelling on another build" in said and f"1 contexts by {here}" in said
    assert builds(Dataset.open(data).manifest, first.teacher_id) == {here: 1, "another build": 1}
    caplog.clear()
    monkeypatch.undo()  # back on this machine's build: the other one's context is said
    with caplog.at_level("WARNING", logger="llm4marl"):
        label(LabelConfig(data=data, rounds=1, limit=3), backend=llm)
    said = " ".join(r.getMessage() for r in caplog.records)
    assert f"labelling on {here}" in said and "1 contexts by another build" in said and f"by {here}" not in said


def test_label_drift_counts_the_choices_and_probabilities_two_labellings_differ_by(labelled: Path, tmp_path: Path):
    import importlib.util

    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(__file__).parents[1] / "benchmarks" / "label_drift.py"
    spec = importlib.util.spec_from_file_location("label_drift", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    ds = Dataset.open(labelled)
    tid = next(iter(ds.manifest["teachers"]))
    rows = len(_labels(labelled))
    assert bench.drift(ds, ds, tid) == {"labels": rows, "choices_differ": 0, "mean_abs_dp": 0.0, "max_abs_dp": 0.0}
    moved = _copy(labelled, tmp_path)
    part = sorted((moved / "labels").glob("*.parquet"))[0]
    table = pq.read_table(part).to_pylist()
    for r in table:  # each distribution reversed: a choice moves wherever it was not a tie
        r["probs"] = r["probs"][::-1]
        r["choice"] = r["options"][max(range(len(r["probs"])), key=r["probs"].__getitem__)]
    pq.write_table(pa.Table.from_pylist(table, schema=pq.read_schema(part)), part)
    out = bench.drift(ds, Dataset.open(moved), tid)
    assert out["labels"] == rows and 0 < out["choices_differ"] <= len(table) and out["max_abs_dp"] > 0


def test_label_surgery_removes_every_option_a_pattern_matches_unless_the_text_says_otherwise(labelled: Path,
                                                                                              tmp_path: Path):
    import importlib.util

    path = Path(__file__).parents[1] / "benchmarks" / "label_surgery.py"
    spec = importlib.util.spec_from_file_location("label_surgery", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    texts = dict(((cid, a), t) for cid, a, t in duckdb.sql(
        f"select context_id, agent, any_value(text) from '{labelled}/observations/*.parquet' group by all").fetchall())
    before = _labels(labelled)
    keep = next(texts[(cid, a)] for cid, a, _, options, *_ in before if any(o.startswith("go to ") for o in options))
    changed, total = bench.operate(labelled, tmp_path / "copy", "go to *", keep)  # one situation's text kept whole
    after = _labels(tmp_path / "copy")
    assert total == len(before) == len(after) and 0 < changed < total
    moved = 0
    for (cid, agent, _, options, old, _), (*same, new, _) in zip(before, after, strict=True):
        assert same[:2] == [cid, agent] and same[3] == options
        hit = [i for i, o in enumerate(options) if o.startswith("go to ")]
        if not hit or keep in texts[(cid, agent)] or sum(p for i, p in enumerate(old) if i not in hit) <= 0:
            assert new == old
            continue
        moved += 1
        assert all(new[i] == 0.0 for i in hit) and abs(sum(new) - 1.0) < 1e-6
    assert moved == changed


def test_the_default_prompt_is_the_one_measured_best_on_the_env(tmp_path, llm):
    """--prompt auto labels LockedHallway-4Rooms with its eight hand-written examples (another
    teacher than kshot's, so both live side by side in one store) and says which template it used."""
    data = tmp_path / "lh4"
    collect(CollectConfig(env="LockedHallway-4Rooms", out=data, episodes=1, policy="skills", seed=0))
    auto = label(LabelConfig(data=data, rounds=1, limit=1), backend=llm)
    kshot = label(LabelConfig(data=data, rounds=1, limit=1, prompt="kshot"), backend=llm)
    assert auto.prompt == "builtin:kshot-lockedhallway-8b" and kshot.prompt == "builtin:kshot"
    assert auto.teacher_id != kshot.teacher_id and auto.contexts_labelled == kshot.contexts_labelled == 1
    teachers = Dataset.open(data).manifest["teachers"]
    assert teachers[auto.teacher_id]["prompt"] == "kshot-lockedhallway-8b"
    example = load_template("kshot-lockedhallway-8b").body.split("\n\n")[1]
    prompts = duckdb.sql(f"""select prompt from '{data}/transcripts/*.parquet'
                             where teacher_id = '{auto.teacher_id}'""").fetchall()
    assert prompts and all(example in p for (p,) in prompts)


def test_a_refresh_finds_a_template_that_moved_by_its_bytes(tiny, llm, tmp_path):
    """Labels made with a template file that has since gone (made built in, as kshot-lockedhallway-8b was,
    or a copy of a built-in) still rebuild their teacher for a refresh: the built-in with the same sha256.
    A file that is gone and is no built-in is a clear error that says what to do."""
    from importlib import resources

    from llm4marl.pipeline.label import teacher_from_manifest

    builtin = resources.files("llm4marl.pipeline.prompts").joinpath("kshot.txt").read_text()
    for name, text in (("copy", builtin), ("mine", builtin.replace("Action:", "Answer:"))):
        data = tmp_path / name / "rbd"
        shutil.copytree(tiny, data)
        template = tmp_path / f"{name}.txt"
        template.write_text(text)
        teacher_id = label(LabelConfig(data=data, prompt=str(template), rounds=1, limit=2), backend=llm).teacher_id
        assert teacher_from_manifest(Dataset.open(data), teacher_id).template.source == str(template)
        template.unlink()
        if name == "copy":
            found = teacher_from_manifest(Dataset.open(data), teacher_id).template
            assert found.source == "builtin:kshot" and found.sha256 == load_template("kshot").sha256
        else:
            with pytest.raises(UserError, match=r"is not there any more and is no built-in.*--no-refresh"):
                teacher_from_manifest(Dataset.open(data), teacher_id)
