"""``llm4marl label DATA --ray ADDRESS``: the situations not yet labelled, labelled by a Ray actor pool.

The distinct situations still to label become a Ray dataset, one row each; an actor pool
(``map_batches`` with ``compute=ActorPoolStrategy(size=workers)``) labels them, each actor holding
one teacher: the in-process GGUF (loaded once per actor) or an HTTP client of a served model.

**Debate and the dataset.** Round r of an agent needs every agent's round r - 1 answer *of the same
situation*, and nothing of any other situation: so a row is a whole joint situation and an actor
runs all its agents and rounds, in order, as a local run does. Rows are independent; rounds never
cross a row boundary.

**The store.** Ray does not write it: its ``write_parquet`` names files with a random uuid and
appends, which would duplicate every key a rerun relabels. The actors return their results to this
process, which writes each batch through the same atomic, locked part writes as a local run, after a
last check under the lock that no other writer stored a situation meanwhile. So a Ray run, a local
run and a resumed run are interchangeable (same teacher id, same rows) and never store a key twice.
A killed actor is restarted and its batch retried (``max_restarts``, ``max_task_retries``); if the
driver itself dies, the batches written are whole and a rerun labels the rest.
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
from llm4marl.pipeline.teacher import ContextLabel, Teacher, TeacherSpec


class LabelActor:
    """One Ray actor: a teacher, built once, labelling batches of situations."""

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
        out = []
        for cid, texts, options in zip(batch["context_id"], batch["texts"], batch["options"], strict=True):
            label = self.teacher.label(str(cid), pickle.loads(texts), pickle.loads(options))
            out.append(pickle.dumps(label))
        return {"context_id": list(batch["context_id"]), "label": out}


def label_with_ray(dataset: Dataset, spec: TeacherSpec, template: Template, task: str, backend: dict[str, Any],
                   items: list[tuple[str, list[str], list[tuple[str, ...]]]], address: str, workers: int,
                   batch_contexts: int, write: Callable[[list[ContextLabel]], list[ContextLabel]],
                   on_progress: Callable[[int, int, int], None] | None = None) -> list[ContextLabel]:
    """Label ``items`` on a Ray actor pool of ``workers``; ``write`` stores each batch (under the
    store's lock) and returns what of it was new. Returns the labels this run stored."""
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
    rows = [{"context_id": cid, "texts": pickle.dumps(texts), "options": pickle.dumps(options)}
            for cid, texts, options in items]
    stored: list[ContextLabel] = []
    done = calls = 0
    try:
        ds = ray.data.from_items(rows, override_num_blocks=max(1, len(rows) // batch_contexts))
        with warnings.catch_warnings():  # restarts have no named parameter yet: Ray warns of ray_remote_args
            warnings.simplefilter("ignore")
            labelled = ds.map_batches(
                LabelActor, fn_constructor_kwargs={"spec": spec, "template": template, "task": task,
                                                   "backend": backend},
                batch_size=batch_contexts, batch_format="numpy", compute=ray.data.ActorPoolStrategy(size=workers),
                num_cpus=threads, max_restarts=3, max_task_retries=3)
        for batch in labelled.iter_batches(batch_size=None, batch_format="numpy"):
            results = [pickle.loads(b) for b in batch["label"]]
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
