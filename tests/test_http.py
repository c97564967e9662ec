"""Score mode over HTTP: `llm4marl serve` (the in-process scores to the bit), llama-cpp-python's own
server (the same choices, numbers within its batching's reach), and what a client must survive."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import ClassVar

import duckdb
import numpy as np
import pytest
from conftest import free_port

from llm4marl.datasets.store import Dataset
from llm4marl.errors import UserError
from llm4marl.pipeline.backends import OpenAIBackend
from llm4marl.pipeline.label import LabelConfig, label
from llm4marl.pipeline.prompt import load_template, task_for
from llm4marl.pipeline.serve import make_server

OPTIONS = ("explore", "go to red door", "open red door", "wait")


def _prompt(observation: str = "You are agent 1. Agent 1 sees a closed red door and agent 2, and holds nothing."
            ) -> str:
    return load_template("kshot").render(task_for("redbluedoors", {}), observation, 0, OPTIONS)


@pytest.fixture(scope="module")
def served(llm):
    """`llm4marl serve`'s server on the session's in-process model, in a thread of this process."""
    server = make_server(llm, "127.0.0.1", free_port())
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def _labels(data: Path) -> list[tuple]:
    return duckdb.sql(f"""select context_id, agent, round, options, probs, choice, teacher_id
                          from '{data}/labels/*.parquet' order by all""").fetchall()


def test_scores_over_http_are_the_in_process_scores(llm, served):
    http = OpenAIBackend(served)
    assert http.lists and http.sha256 == llm.sha256 and http.name == llm.name
    prompt = _prompt()
    over_http = http.score(prompt, [o + "}" for o in OPTIONS])
    local = llm.score(prompt, [o + "}" for o in OPTIONS])
    assert over_http.logprobs == local.logprobs and over_http.lengths == local.lengths  # to the bit
    side = http.score(prompt, [o + "}" for o in OPTIONS], batch_options=True)
    assert side.logprobs == llm.score(prompt, [o + "}" for o in OPTIONS], batch_options=True).logprobs
    assert side.logprobs != local.logprobs  # it asked for the side-by-side decoding


def test_batch_options_a_label_run_on_its_own_teacher(tiny, tmp_path, llm, served):
    here, there = tmp_path / "here", tmp_path / "there"
    shutil.copytree(tiny, here)
    shutil.copytree(tiny, there)
    a = label(LabelConfig(data=here, rounds=1, limit=3, batch_options=True), backend=llm)
    b = label(LabelConfig(data=there, rounds=1, limit=3, batch_options=True, backend="openai", base_url=served))
    plain = label(LabelConfig(data=here, rounds=1, limit=3), backend=llm)
    assert a.teacher_id == b.teacher_id != plain.teacher_id and plain.contexts_labelled == 3
    assert sorted(r for r in _labels(here) if r[-1] == a.teacher_id) == _labels(there)


def test_a_label_run_over_http_is_the_in_process_teacher(tiny, tmp_path, llm, served):
    here, there = tmp_path / "here", tmp_path / "there"
    shutil.copytree(tiny, here)
    shutil.copytree(tiny, there)
    a = label(LabelConfig(data=here, rounds=2, limit=4), backend=llm)
    b = label(LabelConfig(data=there, rounds=2, limit=4, backend="openai", base_url=served, concurrency=3))
    assert a.teacher_id == b.teacher_id and b.contexts_labelled == 4
    assert _labels(here) == _labels(there)
    entry = Dataset.open(there).manifest["teachers"][b.teacher_id]
    assert entry["backend"] == "openai" and entry["base_url"] == served


def test_llama_cpp_python_server_gives_the_same_choices(llm, server):
    """Its echoed log-probabilities cost ~0.6 s a prompt token (it sorts Gemma's 262k-token
    vocabulary in Python for each), so a short prompt; and it runs with n_ubatch 1 here, so its
    numbers differ from in-process by llama.cpp's batching (measured 0.07-0.16 nats an option)."""
    http = OpenAIBackend(server)
    assert not http.lists  # one prompt a request: it refuses a list
    prefix = "Agent 1 holds the red key and stands next to the closed red door. Agent 1 should: {"
    options = ["open the red door}", "explore the room}"]
    over_http = http.score(prefix, options)
    local = llm.score(prefix, options)
    assert over_http.lengths == local.lengths
    assert np.max(np.abs(np.array(over_http.logprobs) - np.array(local.logprobs))) < 0.3
    p_http = np.exp(np.array(over_http.logprobs) / over_http.lengths)
    p_local = np.exp(np.array(local.logprobs) / local.lengths)
    assert abs(p_http[0] / p_http.sum() - p_local[0] / p_local.sum()) < 0.03


class _Stub(BaseHTTPRequestHandler):
    """A server that fails the first ``fail`` completions with 503, then echoes each character as
    a token of log-probability -1 (or, with ``no_logprobs``, answers as llama.cpp's llama-server)."""

    fail = 0
    no_logprobs = False
    seen: ClassVar[list[dict]] = []

    def log_message(self, *args):
        pass

    def _send(self, code, payload):
        data = json.dumps(payload).encode()
        self.send_response(code)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def do_GET(self):
        self._send(200, {"data": [{"id": "stub", "owned_by": "stub"}]})

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        type(self).seen.append(body)
        if type(self).fail > 0:
            type(self).fail -= 1
            self._send(503, {"error": "busy"})
            return
        text = body["prompt"]
        logprobs = None if self.no_logprobs else {
            "tokens": [*text, "!"], "token_logprobs": [None] + [-1.0] * len(text)}
        self._send(200, {"choices": [{"index": 0, "text": text + "!", "logprobs": logprobs}]})


@pytest.fixture
def stub():
    _Stub.fail, _Stub.no_logprobs, _Stub.seen = 0, False, []
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Stub)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield _Stub, f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def test_alignment_and_retries(stub):
    state, url = stub
    http = OpenAIBackend(url, retries=3, concurrency=2)
    state.fail = 2  # two 503s, then answers
    scores = http.score("ab: {", ["x}", "yzw}"])
    assert scores.logprobs == [-2.0, -4.0] and scores.lengths == [2, 4]  # the generated "!" is not counted
    assert len(state.seen) == 2 + 3 and all(b["echo"] and b["max_tokens"] == 1 for b in state.seen)
    with pytest.raises(UserError, match=r"--batch-options is a setting of in-process llama\.cpp"):
        http.score("ab: {", ["x}"], batch_options=True)  # another server batches as it likes


def test_a_server_without_prompt_logprobs_is_a_clear_error(stub):
    state, url = stub
    state.no_logprobs = True
    with pytest.raises(UserError, match=r"no prompt log-probabilities .* llama-server"):
        OpenAIBackend(url).score("ab: {", ["x}"])
    with pytest.raises(UserError, match=r"cannot reach an OpenAI-compatible server .* after 2 tries"):
        OpenAIBackend(f"http://127.0.0.1:{free_port()}", retries=1)
    with pytest.raises(UserError, match="--concurrency is for --backend openai"):
        label(LabelConfig(data=Path("."), concurrency=2))


def _serve(port: int) -> subprocess.Popen:
    cli = str(Path(sys.executable).with_name("llm4marl"))
    proc = subprocess.Popen([cli, "serve", "--port", str(port), "--threads", "1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                return proc
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise AssertionError("llm4marl serve did not start")


def test_a_server_that_dies_mid_run_loses_nothing(tiny, tmp_path, llm):
    here, there = tmp_path / "here", tmp_path / "there"
    shutil.copytree(tiny, here)
    shutil.copytree(tiny, there)
    port = free_port()
    proc = _serve(port)
    url = f"http://127.0.0.1:{port}"
    config = LabelConfig(data=there, rounds=2, batch_contexts=1, backend="openai", base_url=url)
    killer = threading.Thread(target=lambda: (_wait_for_parts(there, 2), proc.kill()), daemon=True)
    killer.start()
    with pytest.raises(UserError, match="cannot reach"):
        label(config)
    killer.join()
    written = len(list((there / "labels").glob("*.parquet")))
    assert written >= 2
    proc = _serve(port)
    try:
        again = label(config)
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    assert again.contexts_done_before >= written
    label(LabelConfig(data=here, rounds=2), backend=llm)
    assert _labels(here) == _labels(there)  # every context once, the in-process labels


def _wait_for_parts(data: Path, n: int) -> None:
    deadline = time.time() + 300
    while time.time() < deadline and len(list((data / "labels").glob("*.parquet"))) < n:
        time.sleep(0.05)


def test_serve_on_a_taken_port_is_a_clear_error():
    from typer.testing import CliRunner

    from llm4marl.cli import app

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        result = CliRunner().invoke(app, ["serve", "--port", str(taken.getsockname()[1]), "--threads", "1"])
    assert result.exit_code == 2 and "cannot listen on 127.0.0.1" in result.output and "--port" in result.output
