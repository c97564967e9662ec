"""Stage two, ``label``: teacher distributions for the distinct situations of a dataset.

Only distinct joint situations (``context_id``) are asked about, and only those not yet labelled by
the same teacher (model, template, mode, rounds and every other setting: ``TeacherSpec``), so a
rerun makes no LLM call. Work is written in batches of whole situations, transcripts first and
then labels under the same part name; a situation counts as labelled when its labels part exists,
and a transcripts part whose labels part never landed (a kill in between) is removed and redone.
``shard = (i, n)`` labels only the situations whose id is ``i`` modulo ``n``: workers on several
machines fill disjoint parts of one dataset.
"""

from __future__ import annotations

import functools
import logging
import time
import uuid
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq

from llm4marl.datasets import claims
from llm4marl.datasets.card import builds
from llm4marl.datasets.format import LABEL_PART, LABEL_PART_RE, LABEL_SCHEMA, LABELS, TRANSCRIPT_SCHEMA, TRANSCRIPTS
from llm4marl.datasets.store import Dataset, now_iso
from llm4marl.envs import resolve
from llm4marl.errors import UserError
from llm4marl.pipeline.backends import (
    DEFAULT_N_CTX,
    Backend,
    LlamaCppBackend,
    OpenAIBackend,
    check_gguf,
    default_model_path,
    embedded_sha256,
    file_sha256,
    llama_build,
)
from llm4marl.pipeline.prompt import Template, builtin_with_sha256, debate_lines, load_template, task_for, template_for
from llm4marl.pipeline.teacher import (
    AGGREGATES,
    AnswerKey,
    ContextLabel,
    Teacher,
    TeacherSpec,
    aggregate,
    answer_key,
    debate_ask,
    spec_dict,
)

log = logging.getLogger(__name__)
BACKENDS = ("llama", "openai")

@dataclass(frozen=True)
class LabelConfig:
    """Settings of one ``label`` run; the teacher's own settings are those of :class:`TeacherSpec`."""

    data: Path
    model: Path | None = None        # a GGUF file; None: the embedded Gemma 3 270M
    backend: str = "llama"           # llama (in-process) | openai (an OpenAI-compatible server)
    base_url: str | None = None      # openai: the server, e.g. http://127.0.0.1:8000
    model_name: str | None = None    # openai: the served model id (default: the server's first)
    prompt: str = "auto"             # a built-in template name or a template file; auto: the env's measured best
    mode: str = "score"              # score | sample
    rounds: int = 2                  # debate rounds (1: no debate)
    aggregate: str = "last"          # the teacher training reads: last round | mean over rounds
    length_norm: bool = True         # per-token likelihood: the best elicitation measured (README)
    order_average: int = 1
    batch_options: bool = False      # score: decode a prompt's options side by side (faster; own numerics)
    calibrate: str = "none"          # score: none | na | premise (content-free calibration, issue 14)
    debate: str = "performs"         # debate rounds say the others' choices as: performs | plans | distribution
    samples: int = 10
    temperature: float = 1.0
    max_retries: int = 3
    max_tokens: int = 16
    seed: int = 0
    shard: tuple[int, int] = (0, 1)  # (i, n): label the contexts whose id is i modulo n
    batch_contexts: int = 8          # contexts per written part (the most a kill can cost)
    n_ctx: int = DEFAULT_N_CTX
    threads: int | None = None       # llama.cpp threads (default: all cores)
    limit: int | None = None         # label at most this many contexts, the most visited first
    concurrency: int = 1             # openai: contexts asked at once (servers batch them)
    ray: str | None = None           # label on Ray: "local" (start one here), "auto", "ray://HOST:PORT"
    workers: int = 2                 # ray: actors, each one teacher (threads = --threads, default 1)


@dataclass
class LabelResult:
    teacher_id: str
    contexts_total: int      # distinct contexts in this shard
    contexts_done_before: int
    contexts_labelled: int   # by this run
    invalid: int             # contexts with no valid reply (sample mode), labelled uniform
    llm_calls: int
    reused: int              # (agent, round) answers reused from an identical prompt (score mode)
    seconds: float
    manifest: dict[str, Any]
    elsewhere: dict[str, int] = field(default_factory=dict)  # another live writer -> contexts left to it
    prompt: str = ""         # the template's source ("builtin:kshot" or a path): what --prompt auto chose


def _check(config: LabelConfig) -> None:
    i, n = config.shard
    if n < 1 or not 0 <= i < n:
        raise UserError(f"--shard must be i/n with 0 <= i < n, got {i}/{n}.")
    if config.backend not in BACKENDS:
        raise UserError(f"unknown --backend {config.backend!r}; choose llama or openai.")
    if config.backend == "openai" and not config.base_url:
        raise UserError("--backend openai needs --base-url (e.g. http://127.0.0.1:8000).")
    if config.aggregate not in AGGREGATES:
        raise UserError(f"unknown --aggregate {config.aggregate!r}; choose last, mean or first.")
    if config.batch_contexts < 1:
        raise UserError("batch_contexts must be at least 1.")
    if config.concurrency < 1:
        raise UserError(f"--concurrency must be at least 1, got {config.concurrency}.")
    if config.workers < 1:
        raise UserError(f"--workers must be at least 1, got {config.workers}.")
    if config.concurrency > 1 and config.backend != "openai":
        raise UserError("--concurrency is for --backend openai (the in-process model answers one prompt at a "
                        "time; use --threads for its cores, or --shard to run several processes).")


def parse_shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise UserError(f"--shard takes i/n (e.g. 0/4), got {text!r}.") from None
    return i, n


def distinct_contexts(dataset: Dataset) -> dict[str, tuple[list[str], list[tuple[str, ...]]]]:
    """context_id -> (texts, options) per agent, over all observation parts, the most visited
    contexts first (ties by id): a limited or interrupted label run has the labels that matter most."""
    if not dataset.part_paths("observations"):
        raise UserError(f"{dataset.root} has no observations yet: run `llm4marl collect --out {dataset.root}`.")
    try:
        rows = duckdb.sql(f"""
            select context_id, agent, any_value(text), any_value(options), count(*) as n
            from read_parquet({dataset.sql_glob("observations")})
            group by context_id, agent order by context_id, agent""").fetchall()
    except duckdb.Error as e:
        raise UserError(f"cannot read the observation parts of {dataset.root}: {e}") from None
    out: dict[str, tuple[list[str], list[tuple[str, ...]]]] = {}
    visits: dict[str, int] = {}
    for cid, _agent, text, options, n in rows:
        texts, opts = out.setdefault(cid, ([], []))
        texts.append(text)
        opts.append(tuple(options))
        visits[cid] = visits.get(cid, 0) + n
    return {cid: out[cid] for cid in sorted(out, key=lambda c: (-visits[c], c))}


def in_shard(context_id: str, shard: tuple[int, int]) -> bool:
    return int(context_id, 16) % shard[1] == shard[0]


@functools.lru_cache(maxsize=65536)
def _part_contexts(path: str, _mtime_ns: int, _size: int) -> frozenset[str]:
    return frozenset(pq.read_table(path, columns=["context_id"]).column(0).to_pylist())


def labelled_contexts(dataset: Dataset, teacher_id: str) -> set[str]:
    """The contexts ``teacher_id``'s label parts hold (each part is read once per process: parts
    never change once written)."""
    done: set[str] = set()
    for path in dataset.part_paths(LABELS):
        m = LABEL_PART_RE.match(path.name)
        if m and m["teacher"] == teacher_id:
            st = path.stat()
            done.update(_part_contexts(str(path), st.st_mtime_ns, st.st_size))
    return done


def _remove_orphan_transcripts(dataset: Dataset, teacher_id: str) -> int:
    """Transcript parts whose labels part never landed (a kill between the two writes). Under the
    store's lock, since both parts of a batch are written under it: an orphan seen then is a dead
    writer's."""
    removed = 0
    with dataset.locked():
        labels = {p.name for p in dataset.part_paths(LABELS)}
        for path in dataset.part_paths(TRANSCRIPTS):
            m = LABEL_PART_RE.match(path.name)
            if m and m["teacher"] == teacher_id and path.name not in labels:
                dataset.remove_part(TRANSCRIPTS, path.name)
                removed += 1
    return removed


def _model_identity(config: LabelConfig) -> tuple[str, str, Path | None]:
    """(name, sha256, path) of the in-process model, without loading it."""
    if config.model is None:
        path = default_model_path()
        return path.name, embedded_sha256() or file_sha256(path), None
    path = Path(config.model)
    check_gguf(path)
    return path.name, file_sha256(path), path


def make_spec(config: LabelConfig, template: Template, model: str, model_sha256: str) -> TeacherSpec:
    spec = TeacherSpec(model=model, model_sha256=model_sha256, prompt=template.name,
                       prompt_sha256=template.sha256, mode=config.mode, rounds=config.rounds,
                       length_norm=config.length_norm, order_average=config.order_average,
                       samples=config.samples, temperature=config.temperature, max_retries=config.max_retries,
                       max_tokens=config.max_tokens, seed=config.seed, batch_options=config.batch_options,
                       calibrate=config.calibrate, debate=config.debate)
    spec.check()
    return spec


def _tables(result: list[ContextLabel], texts: dict[str, list[str]], spec: TeacherSpec) -> tuple[pa.Table, pa.Table]:
    created = now_iso()
    tid = spec.teacher_id
    labels: dict[str, list] = {f.name: [] for f in LABEL_SCHEMA}
    calls: dict[str, list] = {f.name: [] for f in TRANSCRIPT_SCHEMA}
    for ctx in result:
        for lab in ctx.labels:
            for key, value in (("context_id", ctx.context_id), ("agent", lab.agent), ("round", lab.round),
                               ("options", list(lab.options)), ("probs", [float(p) for p in lab.probs]),
                               ("choice", lab.choice), ("valid", lab.valid),
                               ("text", texts[ctx.context_id][lab.agent]), ("mode", spec.mode),
                               ("teacher_id", tid), ("model", spec.model), ("model_sha256", spec.model_sha256),
                               ("prompt_sha256", spec.prompt_sha256), ("created_at", created)):
                labels[key].append(value)
        for k, call in enumerate(ctx.calls):
            for key, value in (("call_id", f"{tid}-{ctx.context_id}-{k}"), ("context_id", ctx.context_id),
                               ("agent", call.agent), ("round", call.round), ("prompt", call.prompt),
                               ("response", call.response), ("option_scores", call.option_scores),
                               ("parsed", call.parsed), ("prompt_tokens", call.prompt_tokens),
                               ("completion_tokens", call.completion_tokens), ("latency_s", call.latency_s),
                               ("seed", call.seed), ("teacher_id", tid)):
                calls[key].append(value)
    return (pa.Table.from_pydict(labels, schema=LABEL_SCHEMA),
            pa.Table.from_pydict(calls, schema=TRANSCRIPT_SCHEMA))


def label(
    config: LabelConfig,
    on_progress: Callable[[int, int, int], None] | None = None,
    backend: Backend | None = None,
) -> LabelResult:
    """Run stage two. ``on_progress(done, total, llm_calls)`` after each context; ``backend``
    overrides the one the config names (tests, a model already loaded)."""
    _check(config)
    started = time.perf_counter()
    dataset = Dataset.open(config.data)
    spec_env = resolve(dataset.manifest["env"]["id"])
    task = task_for(spec_env.family, dataset.manifest["env"]["kwargs"])
    template = load_template(template_for(config.prompt, spec_env.id, dataset.manifest["env"]["kwargs"],
                                          spec_env.defaults))
    if backend is None and config.backend == "openai":
        backend = OpenAIBackend(config.base_url or "", config.model_name, n_ctx=config.n_ctx,
                                concurrency=config.concurrency)
    if backend is not None:
        model, model_sha, model_path = backend.name, backend.sha256, None
    else:
        model, model_sha, model_path = _model_identity(config)
    spec = make_spec(config, template, model, model_sha)
    tid = spec.teacher_id

    contexts = {cid: v for cid, v in distinct_contexts(dataset).items() if in_shard(cid, config.shard)}
    done = labelled_contexts(dataset, tid) & set(contexts)
    todo = [cid for cid in contexts if cid not in done]  # the most visited first
    if config.limit is not None:
        todo = todo[: max(0, config.limit - len(done))]
    with dataset.locked() as manifest:
        teachers = manifest.setdefault("teachers", {})
        entry = teachers.setdefault(tid, {
            **spec_dict(spec), "prompt_source": template.source, "created_at": now_iso(),
            "backend": config.backend, "model_path": None if model_path is None else str(Path(model_path).resolve()),
            "base_url": config.base_url, "model_name": config.model_name, "n_ctx": config.n_ctx})
        entry["aggregate"] = config.aggregate
    calls = labelled = invalid = reused = 0
    elsewhere: dict[str, str] = {}
    if todo and config.ray:
        results = _label_on_ray(config, dataset, spec, template, task, model_path,
                                [(cid, *contexts[cid]) for cid in todo], on_progress)
        labelled, invalid = len(results), sum(not r.valid for r in results)
        calls, reused = sum(len(r.calls) for r in results), sum(r.reused for r in results)
    elif todo:
        if backend is None:
            backend = LlamaCppBackend(model_path, n_ctx=config.n_ctx, n_threads=config.threads)
        warn_other_builds(dataset, tid, getattr(backend, "build", None))
        teacher = Teacher(backend, template, spec, task)
        remember_stored(dataset, teacher)
        _check_prompt_lengths(teacher, contexts, todo, spec)
        run = label_contexts(dataset, teacher, [(cid, *contexts[cid]) for cid in todo],
                             max(config.batch_contexts, config.concurrency), on_progress, config.concurrency)
        results, elsewhere = run.results, run.elsewhere
        labelled, invalid = len(results), sum(not r.valid for r in results)
        calls, reused = sum(len(r.calls) for r in results), sum(r.reused for r in results)
    return LabelResult(tid, len(contexts), len(done), labelled, invalid, calls, reused,
                       time.perf_counter() - started, dataset.manifest,
                       {owner: sum(o == owner for o in elsewhere.values()) for owner in set(elsewhere.values())},
                       template.source)


def _label_on_ray(config: LabelConfig, dataset: Dataset, spec: TeacherSpec, template: Any, task: str,
                  model_path: Path | None, items: list, on_progress: Callable[[int, int, int], None] | None,
                  ) -> list[ContextLabel]:
    from llm4marl.pipeline.ray_label import label_with_ray

    texts = {cid: t for cid, t, _ in items}
    # the workers' build where they run here (a local Ray), else unknown: a remote node's CPU is its own
    build = (llama_build() if config.backend == "llama" else f"server {config.base_url}") \
        if (config.ray or "local") == "local" else None
    backend = {"kind": config.backend, "model_path": None if model_path is None else str(Path(model_path).resolve()),
               "base_url": config.base_url, "model_name": config.model_name, "n_ctx": config.n_ctx,
               "threads": config.threads or 1}
    warn_other_builds(dataset, spec.teacher_id, build)
    _remove_orphan_transcripts(dataset, spec.teacher_id)
    return label_with_ray(dataset, spec, template, task, backend, items, config.ray or "local", config.workers,
                          config.batch_contexts, lambda batch: _store(dataset, batch, texts, spec, build),
                          stored_answers(dataset, spec), on_progress)


def _store(dataset: Dataset, batch: list[ContextLabel], texts: dict[str, list[str]], spec: TeacherSpec,
           build: str | None = None) -> list[ContextLabel]:
    """Write what of ``batch`` no writer stored meanwhile (checked under the lock); returns it."""
    with dataset.locked():
        done = labelled_contexts(dataset, spec.teacher_id)
        keep = [r for r in batch if r.context_id not in done]
        if keep:
            _write_batch(dataset, keep, texts, spec, build)
    return keep


def remember_stored(dataset: Dataset, teacher: Teacher) -> int:
    """Prime a score-mode teacher with every answer its labels in ``dataset`` hold (a resumed or
    extended run, a refresh during training asks no prompt twice). Returns how many."""
    answers = stored_answers(dataset, teacher.spec)
    teacher._answers.update(answers)
    return len(answers)


def stored_answers(dataset: Dataset, spec: TeacherSpec) -> dict[AnswerKey, list[float]]:
    """Score mode: the answer of every prompt the teacher's labels in ``dataset`` hold, by its key."""
    if spec.mode != "score":
        return {}
    tid = spec.teacher_id
    rows: dict[str, list[dict]] = {}
    for path in dataset.part_paths(LABELS):
        m = LABEL_PART_RE.match(path.name)
        if m and m["teacher"] == tid:
            for row in pq.read_table(path, columns=["context_id", "agent", "round", "options", "probs",
                                                    "text"]).to_pylist():
                rows.setdefault(row["context_id"], []).append(row)
    answers = {}
    for cid, context in rows.items():
        said = {(r["round"], r["agent"]): (tuple(r["options"]), list(r["probs"])) for r in context}
        for r in context:
            previous = {a: c for (round_, a), c in said.items() if round_ == r["round"] - 1}
            ask = debate_ask(spec, cid, r["agent"], r["round"], r["text"], tuple(r["options"]), previous)
            if ask.round > 1 and spec.debate == "conflicts" and not ask.debate:
                continue  # its round-1 answer, not asked again
            probs = dict(zip(r["options"], r["probs"], strict=True))
            answers[answer_key(spec, ask)] = [probs[o] for o in ask.options]
    return answers


@dataclass
class Labelled:
    """What :func:`label_contexts` did."""

    results: list[ContextLabel]                              # labelled and stored by this process
    elsewhere: dict[str, str] = field(default_factory=dict)  # context -> the live process that claimed it
    already: int = 0                                         # found labelled meanwhile (by another writer)


def label_contexts(dataset: Dataset, teacher: Teacher, items: list[tuple[str, list[str], list[tuple[str, ...]]]],
                   batch_contexts: int = 8, on_progress: Callable[[int, int, int], None] | None = None,
                   concurrency: int = 1) -> Labelled:
    """Label ``items`` ((context_id, texts, options)) and write them in atomic batches.

    Safe with any number of writers of the same teacher on one store: each batch is claimed under
    the store's lock first (contexts another live writer holds are left to it, see
    :mod:`llm4marl.datasets.claims`), and its parts are written under the lock after a last check,
    so no (context, agent, round) of a teacher is ever stored twice. With ``concurrency`` > 1 (a
    thread-safe backend: HTTP), that many contexts of a batch are asked at once."""
    spec, tid = teacher.spec, teacher.spec.teacher_id
    texts = {cid: t for cid, t, _ in items}
    out = Labelled([])
    calls = considered = 0
    queue = list(items)
    _remove_orphan_transcripts(dataset, tid)
    while queue:
        with dataset.locked():
            done = labelled_contexts(dataset, tid)
            others = claims.held_by_others(dataset, tid)
            batch_items, rest = [], []
            for item in queue:
                if item[0] in done:
                    out.already += 1
                elif item[0] in others:
                    out.elsewhere[item[0]] = others[item[0]]
                elif len(batch_items) < batch_contexts:
                    batch_items.append(item)
                else:
                    rest.append(item)
            considered += len(queue) - len(batch_items) - len(rest)
            queue = rest
            if not batch_items:
                break
            claim = claims.take(dataset, tid, [cid for cid, _, _ in batch_items])
        pool = ThreadPoolExecutor(concurrency) if concurrency > 1 else None
        try:
            batch = []
            asked = (pool.map(lambda item: teacher.label(*item), batch_items) if pool is not None
                     else (teacher.label(*item) for item in batch_items))
            for result in asked:
                batch.append(result)
                calls += len(batch[-1].calls)
                considered += 1
                claim.touch()
                if on_progress is not None:
                    on_progress(considered, len(items), calls)
            keep = _store(dataset, batch, texts, spec, getattr(teacher.backend, "build", None))
            out.already += len(batch) - len(keep)
            out.results.extend(keep)
        finally:
            if pool is not None:
                pool.shutdown(wait=False, cancel_futures=True)
            with dataset.locked():
                claims.release(claim)
    if on_progress is not None:
        on_progress(len(items), len(items), calls)
    return out


def _write_batch(dataset: Dataset, batch: list[ContextLabel], texts: dict[str, list[str]], spec: TeacherSpec,
                 build: str | None = None) -> None:
    """Transcripts, then labels under the same part name (a context counts as labelled once its
    labels part exists); the labels part's entry names the ``build`` that scored it, when known."""
    tid = spec.teacher_id
    label_table, call_table = _tables(batch, texts, spec)
    name = LABEL_PART.format(teacher=tid, batch=uuid.uuid4().hex[:16])
    dataset.write_part(TRANSCRIPTS, name, call_table, {"teacher_id": tid})
    dataset.write_part(LABELS, name, label_table, {
        "teacher_id": tid, "contexts": len(batch), "llm_calls": call_table.num_rows,
        "invalid_contexts": sum(not c.valid for c in batch), **({"build": build} if build else {})})


def warn_other_builds(dataset: Dataset, teacher_id: str, build: str | None) -> None:
    """Say so when new labels of a teacher are about to come from another build than its stored ones."""
    other = {b: n for b, n in builds(dataset.manifest, teacher_id).items() if b != build}
    if build is None or not other:
        return
    said = "; ".join(f"{n} contexts by {b}" for b, n in sorted(other.items()))
    log.warning("teacher %s: labelling on %s, where %s holds %s. Scores are the same to the bit on one build "
                "and CPU, not across them (a near tie can flip): compare labels of one build, or relabel a "
                "copy here (docs/results.md, \"Where labels differ\").", teacher_id, build, dataset.root, said)


def teacher_from_manifest(dataset: Dataset, teacher_id: str) -> Teacher:
    """Rebuild the teacher a dataset was labelled with (model, template, every setting), to label
    new situations the same way. Fails clearly if the model or template is no longer there or is
    not the same file."""
    entry = dataset.manifest.get("teachers", {}).get(teacher_id)
    if entry is None:
        raise UserError(f"{dataset.root} has no teacher {teacher_id}.")
    source = entry["prompt_source"].removeprefix("builtin:")
    if entry["prompt_source"].startswith("builtin:") or Path(source).is_file():
        template = load_template(source)
    else:  # a file no longer there: the same bytes as a built-in do (a template made built in, a copy)
        found = builtin_with_sha256(entry["prompt_sha256"])
        if found is None:
            raise UserError(f"the template {source} that labelled {dataset.root} is not there any more and is no "
                            "built-in: put the file back to label new situations the same way, or train with "
                            "--no-refresh.")
        template = found
    if template.sha256 != entry["prompt_sha256"]:
        raise UserError(f"the template {entry['prompt_source']} changed since {dataset.root} was labelled; "
                        "new labels would not match the old ones (use --no-refresh).")
    backend: Backend
    if entry.get("backend", "llama") == "openai":
        backend = OpenAIBackend(entry["base_url"], entry.get("model_name"), n_ctx=entry.get("n_ctx", DEFAULT_N_CTX))
    else:
        path = entry.get("model_path")
        backend = LlamaCppBackend(None if path is None else Path(path), n_ctx=entry.get("n_ctx", DEFAULT_N_CTX))
    keys = set(TeacherSpec.__dataclass_fields__)
    spec = TeacherSpec(**{k: v for k, v in entry.items() if k in keys})
    if spec.teacher_id != teacher_id or backend.sha256 != spec.model_sha256:
        raise UserError(f"the model or settings behind teacher {teacher_id} are not the ones available now "
                        f"({backend.name}); new labels would not match (use --no-refresh).")
    warn_other_builds(dataset, teacher_id, getattr(backend, "build", None))
    family = resolve(dataset.manifest["env"]["id"]).family
    return Teacher(backend, template, spec, task_for(family, dataset.manifest["env"]["kwargs"]))


def _check_prompt_lengths(teacher: Teacher, contexts: dict, todo: list[str], spec: TeacherSpec) -> None:
    """Fail before any work if the longest prompt cannot fit the context window."""
    longest = max(((cid, a) for cid in todo for a in range(len(contexts[cid][0]))),
                  key=lambda ca: len(contexts[ca[0]][0][ca[1]]) + len(", ".join(contexts[ca[0]][1][ca[1]])))
    cid, agent = longest
    texts, options = contexts[cid]
    said = {}  # a generous guess at the debate: each other agent's three longest options said
    for j in range(len(texts)):
        top = tuple(sorted(options[j], key=len, reverse=True)[:3])
        said[j] = (top, [0.4, 0.3, 0.3][: len(top)])
    style = "plans" if spec.debate == "conflicts" else spec.debate  # conflicts says a subset of what plans says
    debate = debate_lines(said, agent, style)
    prompt = teacher.prompt(texts[agent], agent, options[agent], debate if spec.rounds > 1 else "")
    extra = max(len(o) for o in options[agent]) // 2 + 4 + teacher.template.reasoning_tokens + \
        (spec.max_tokens if spec.mode == "sample" else 0)
    n = teacher.backend.count_tokens(prompt) + extra
    if n > teacher.backend.n_ctx:
        raise UserError(f"the longest prompt (context {cid}, agent {agent + 1}) needs about {n} tokens, more than "
                        f"the model's context window of {teacher.backend.n_ctx}; raise --n-ctx or use a "
                        "shorter --prompt template.")


def resolve_teacher_id(dataset: Dataset, teacher_id: str | None) -> str:
    teachers = dataset.manifest.get("teachers", {})
    if teacher_id is None:
        if len(teachers) != 1:
            raise UserError(f"{dataset.root} has {len(teachers)} teachers ({', '.join(teachers) or 'none'}); "
                            "name one (--teacher-id).")
        return next(iter(teachers))
    if teacher_id not in teachers:
        raise UserError(f"{dataset.root} has no teacher {teacher_id}; it has: {', '.join(teachers) or 'none'}.")
    return teacher_id


def teacher_distributions(dataset: Dataset, teacher_id: str | None = None,
                          how: str | None = None) -> dict[tuple[str, int], tuple[tuple[str, ...], list[float]]]:
    """(context_id, agent) -> (options, probabilities) of one teacher, aggregated over debate
    rounds (``how``: last | mean; default: what the label run chose). With one teacher in the
    dataset ``teacher_id`` may be omitted."""
    teacher_id = resolve_teacher_id(dataset, teacher_id)
    how = how or dataset.manifest["teachers"][teacher_id].get("aggregate", "last")
    return read_distributions(teacher_parts(dataset, teacher_id), how)


def teacher_parts(dataset: Dataset, teacher_id: str) -> list[Path]:
    """The label parts of one teacher."""
    return [p for p in dataset.part_paths(LABELS) if (m := LABEL_PART_RE.match(p.name)) and m["teacher"] == teacher_id]


def read_distributions(paths: list[Path], how: str) -> dict[tuple[str, int], tuple[tuple[str, ...], list[float]]]:
    """(context_id, agent) -> (options, probabilities aggregated over rounds) from label parts."""
    rounds: dict[tuple[str, int], dict[int, tuple[tuple[str, ...], list[float]]]] = {}
    for path in paths:
        table = pq.read_table(path, columns=["context_id", "agent", "round", "options", "probs"]).to_pylist()
        for row in table:
            rounds.setdefault((row["context_id"], row["agent"]), {})[row["round"]] = (
                tuple(row["options"]), row["probs"])
    out = {}
    for key, per_round in rounds.items():
        ordered = [per_round[r] for r in sorted(per_round)]
        out[key] = (ordered[0][0], aggregate([p for _, p in ordered], how))
    return out
