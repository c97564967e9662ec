"""``llm4marl label DATA --ray ADDRESS``: the situations not yet labelled, labelled by a Ray actor pool.

The situations still to label are taken in waves (``batch_contexts x workers x 16``, 128 x workers by
default). A wave is labelled round by round (:func:`~llm4marl.pipeline.teacher.label_in_rounds`): each round's
distinct prompts not answered yet become a Ray dataset, one prompt a row, and an actor pool
(``map_batches`` with ``compute=ActorPoolStrategy(size=workers)``) answers them, each actor holding
one teacher: the in-process GGUF (loaded once per actor and pool) or an HTTP client of a served
model.

**Debate and the dataset.** Round r of an agent needs every agent's round r - 1 answer of the same
situation: so rounds are successive datasets, and this process builds round r's prompts from round
r - 1's answers. Score mode is deterministic, so this process keeps one memory of answers (primed
with what the store holds): a prompt shared by many situations is asked once in the whole run, as
in a local run (RedBlueDoors-6x6: 218 round-1 prompts, 24 distinct) — when situations themselves
were the rows, each actor's memory was its own and a run asked 1.7x the prompts.

**The store.** Ray does not write it: its ``write_parquet`` names files with a random uuid and
appends, which would duplicate every key a rerun relabels. This process writes each wave's labels
through the same atomic, locked part writes as a local run, after a last check under the lock that
no other writer stored a situation meanwhile. So a Ray run, a local run and a resumed run are
interchangeable (same teacher id, same rows and transcripts) and never store a key twice. A killed
actor is restarted and its batch retried (``max_restarts``, ``max_task_retries``); if this process
dies, the waves written are whole and a rerun labels the rest.
"""

from __future__ import annotations

import logging
import pickle
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from llm4marl.datasets.store import Dataset
from llm4marl.errors import UserError
from llm4marl.pipeline.prompt import Template
from llm4marl.pipeline.teacher import Answer, AnswerKey, Ask, ContextLabel, Teacher, TeacherSpec, label_in_rounds


class LabelActor:
    """One Ray actor: a teacher, built once per pool, answering batches of asks."""

    def __init__(self, spec: TeacherSpec, template: Template, task: str, backend: dict[str, Any]) -> None:
        from llm4marl.pipeline.backends import LlamaCppBackend, OpenAIBackend

        if backend["kind"] == "openai":
            model: Any = OpenAIBackend(backend["base_url"], backend.get("model_name"), n_ctx=backend["n_ctx"])
        else:
            path = backend.get("model_path")
            model = LlamaCppBackend(None if path is None else Path(path), n_ctx=backend["n_ctx"],
                                    n_threads=backend.get("threads"))
        if model.sha256 != spec.model_sha256:
            raise UserError(f"a Ray worker's model ({model.name}, sha256 {model.sha256[:12]}) is not the "
                            f"teacher's ({spec.model_sha256[:12]}): every node needs the same GGUF.")
        self.teacher = Teacher(model, template, spec, task)

    def __call__(self, batch: dict[str, Any]) -> dict[str, Any]:
        answers = [pickle.dumps(self.teacher.answer(pickle.loads(ask))) for ask in batch["ask"]]
        return {"index": list(batch["index"]), "answer": answers}


def label_with_ray(dataset: Dataset, spec: TeacherSpec, template: Template, task: str, backend: dict[str, Any],
                   items: list[tuple[str, list[str], list[tuple[str, ...]]]], address: str, workers: int,
                   batch_contexts: int, write: Callable[[list[ContextLabel]], list[ContextLabel]],
                   memory: dict[AnswerKey, list[float]],
                   on_progress: Callable[[int, int, int], None] | None = None) -> list[ContextLabel]:
    """Label ``items`` on a Ray actor pool of ``workers``; ``write`` stores each wave (under the
    store's lock) and returns what of it was new; ``memory`` holds the answers known (score mode)
    and gains this run's. Returns the labels this run stored."""
    try:
        import ray
        import ray.data
    except ImportError:
        raise UserError("--ray needs Ray: pip install 'llm4marl[ray]'") from None
    threads = backend.get("threads") or 1
    started_here = not ray.is_initialized()
    if started_here:
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.ERROR}
        if address == "local":
            kwargs["num_cpus"] = workers * threads
        else:
            kwargs["address"] = address
        try:
            ray.init(**kwargs)
        except (ConnectionError, ValueError, RuntimeError) as e:
            raise UserError(f"cannot start or join Ray at {address!r} ({e}); --ray local starts one here, "
                            "--ray auto joins this machine's cluster, --ray ray://HOST:10001 a remote one.") from None
    logging.getLogger("ray.data").setLevel(logging.ERROR)
    ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = False
    ctx.verbose_stats_logs = False

    def answer_all(asks: list[Ask]) -> list[Answer]:
        """One round's asks, answered by a fresh actor pool (a dataset per round: rounds depend on
        each other); in their order."""
        if not asks:
            return []
        rows = [{"index": i, "ask": pickle.dumps(a)} for i, a in enumerate(asks)]
        per_batch = max(1, min(batch_contexts, len(rows) // (4 * workers)))  # small batches balance the pool
        ds = ray.data.from_items(rows, override_num_blocks=max(1, len(rows) // per_batch))
        with warnings.catch_warnings():  # restarts have no named parameter yet: Ray warns of ray_remote_args
            warnings.simplefilter("ignore")
            answered = ds.map_batches(
                LabelActor, fn_constructor_kwargs={"spec": spec, "template": template, "task": task,
                                                   "backend": backend},
                batch_size=per_batch, batch_format="numpy",
                compute=ray.data.ActorPoolStrategy(size=min(workers, len(rows))),
                num_cpus=threads, max_restarts=3, max_task_retries=3)
        out: list[Answer | None] = [None] * len(asks)
        for batch in answered.iter_batches(batch_size=None, batch_format="numpy"):
            for i, answer in zip(batch["index"], batch["answer"], strict=True):
                out[int(i)] = pickle.loads(answer)
        if any(a is None for a in out):
            raise UserError("the Ray pool returned fewer answers than it was asked; rerun to label the rest.")
        return out  # type: ignore[return-value]

    stored: list[ContextLabel] = []
    done = calls = 0
    wave = batch_contexts * workers * 16
    try:
        for start in range(0, len(items), wave):
            results = label_in_rounds(spec, items[start:start + wave], answer_all, memory)
            stored.extend(write(results))
            done += len(results)
            calls += sum(len(r.calls) for r in results)
            if on_progress is not None:
                on_progress(done, len(items), calls)
    except ray.exceptions.RayTaskError as e:  # a worker's clear error stays one
        if isinstance(e.cause, UserError):
            raise UserError(str(e.cause)) from None
        raise
    finally:
        if started_here:
            ray.shutdown()
    return stored
