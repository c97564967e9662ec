"""`label --ray`: a local Ray (2 CPUs), an actor pool of two real teachers, one killed mid-run."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import duckdb

from llm4marl.pipeline.label import LabelConfig, label


def _labels(data: Path) -> list[tuple]:
    return duckdb.sql(f"""select context_id, agent, round, options, probs, choice, teacher_id
                          from '{data}/labels/*.parquet' order by all""").fetchall()


def _calls(data: Path) -> list[tuple]:
    return duckdb.sql(f"""select call_id, context_id, agent, round, prompt, option_scores
                          from '{data}/transcripts/*.parquet' order by all""").fetchall()


def _kill_a_worker_at_work(killed: list[int]) -> None:
    """SIGKILL one of the pool's actors a second after it appears (its model loaded, answering)."""
    deadline = time.time() + 600
    while time.time() < deadline:
        found = subprocess.run(["pgrep", "-f", "MapBatches\\(LabelActor\\)"], capture_output=True,
                               text=True).stdout.split()
        if found:
            time.sleep(1.0)
            os.kill(int(found[0]), signal.SIGKILL)
            killed.append(int(found[0]))
            return
        time.sleep(0.05)


def test_ray_labels_are_the_local_labels_even_when_a_worker_dies(tiny, tmp_path, llm):
    here, there = tmp_path / "here", tmp_path / "there"
    shutil.copytree(tiny, here)
    shutil.copytree(tiny, there)
    local = label(LabelConfig(data=here, rounds=2, limit=4), backend=llm)
    killed: list[int] = []
    killer = threading.Thread(target=_kill_a_worker_at_work, args=(killed,), daemon=True)
    killer.start()
    on_ray = label(LabelConfig(data=there, rounds=2, limit=4, ray="local", workers=2, batch_contexts=1))
    killer.join(timeout=5)
    assert killed, "no Ray worker was found to kill"
    assert on_ray.teacher_id == local.teacher_id
    assert on_ray.contexts_labelled == local.contexts_labelled == 4
    assert _labels(here) == _labels(there)  # every situation once, the single-process labels
    assert on_ray.llm_calls == local.llm_calls and on_ray.reused == local.reused  # one memory of answers
    assert _calls(here) == _calls(there)  # the same transcripts, each call with the same situation
    again = label(LabelConfig(data=there, rounds=2, limit=4, ray="local", workers=2))
    assert again.contexts_labelled == 0 and again.llm_calls == 0  # nothing left: Ray is not even started
