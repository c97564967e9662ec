"""``llm4marl serve``: a GGUF behind an OpenAI-compatible completions endpoint, for score mode over HTTP.

Why not llama-cpp-python's own server: on these CPUs it must run with ``--n_ubatch 1`` (it cannot
be told to skip the AMX weight buffers that crash, NOTES.md), so its numbers differ from the
in-process teacher's by 0.07-0.16 nats per option; and its echoed log-probabilities sort the whole
vocabulary in Python for every prompt token, ~0.6 s a token for Gemma's 262k (measured here: 55 s
for an 84-token prompt, against 0.9 s in-process). This server runs the in-process backend
(:class:`~llm4marl.pipeline.backends.LlamaCppBackend`): the same kernels, the same batches, so an
option scored over HTTP has the in-process score to the bit, at the cost of one request.

What it speaks (what :class:`~llm4marl.pipeline.backends.OpenAIBackend` and vLLM clients send):

- ``GET /v1/models``; ``GET /health``.
- ``POST /v1/completions`` with ``prompt`` a string or a list of strings. With ``echo`` and
  ``logprobs`` (``max_tokens`` 0): the log-probability of every prompt token. A list's prompts are
  evaluated as one scoring call: the part all share with the first prompt once, then each one's own
  tokens; the shared tokens' log-probabilities are ``null`` (the first token's always is, as in the
  OpenAI API); ``"llm4marl_batch_options": true`` decodes each prompt's own tokens side by side
  in one batch, as ``label --batch-options`` does in-process; ``"llm4marl_header": "..."`` (the
  text the prompts start with, as every in-process teacher passes it) keeps that part cached from
  one request to the next, which changes no number. Without ``echo``: sampled
  completions (``temperature``, ``seed``, ``stop``, ``max_tokens``); ``top_logprobs`` are not
  returned.

One request at a time holds the model (the backend is not thread-safe); others wait their turn.
"""

from __future__ import annotations

import json
import math
import threading
import time
import uuid
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

from llm4marl.errors import UserError


class _BadRequest(Exception):
    pass


class CompletionServer:
    """The endpoint's logic, apart from HTTP (tests call :meth:`complete` directly)."""

    def __init__(self, backend: Any) -> None:
        self.backend = backend
        self.lock = threading.Lock()

    def models(self) -> dict[str, Any]:
        # the GGUF's sha256: an HTTP label run through this server is the in-process teacher (same id)
        return {"object": "list", "data": [{"id": self.backend.name, "object": "model", "owned_by": "llm4marl",
                                            "created": 0, "sha256": self.backend.sha256}]}

    def complete(self, body: dict[str, Any]) -> dict[str, Any]:
        prompt = body.get("prompt")
        prompts = [prompt] if isinstance(prompt, str) else prompt
        if not isinstance(prompts, list) or not prompts or not all(isinstance(p, str) for p in prompts):
            raise _BadRequest("prompt must be a string or a non-empty list of strings")
        max_tokens = body.get("max_tokens", 16)
        if not isinstance(max_tokens, int) or max_tokens < 0:
            raise _BadRequest("max_tokens must be a non-negative integer")
        with self.lock:
            if body.get("echo"):
                if max_tokens != 0:
                    raise _BadRequest("echo is served with max_tokens 0 only (prompt log-probabilities)")
                header = body.get("llm4marl_header") or ""
                if not isinstance(header, str):
                    raise _BadRequest("llm4marl_header must be a string")
                choices, n_prompt = self._echo(prompts, body.get("logprobs") is not None,
                                               bool(body.get("llm4marl_batch_options")), header)
                usage = {"prompt_tokens": n_prompt, "completion_tokens": 0, "total_tokens": n_prompt}
            else:
                choices, usage = self._generate(prompts, body, max_tokens)
        return {"id": f"cmpl-{uuid.uuid4().hex}", "object": "text_completion", "created": int(time.time()),
                "model": self.backend.name, "choices": choices, "usage": usage}

    def _echo(self, prompts: list[str], with_logprobs: bool, batch_options: bool, header: str = ""
              ) -> tuple[list[dict[str, Any]], int]:
        b = self.backend
        ids = [b.tokenize(p) for p in prompts]
        _, values, _ = b.prompt_logprobs(ids, batch_options, b.header_tokens(header))
        choices = []
        for i, (text, toks, lp) in enumerate(zip(prompts, ids, values, strict=True)):
            pieces = _pieces(b, toks[1:])  # the BOS is not echoed
            logprobs = None
            if with_logprobs:
                offsets, at = [], 0
                for piece in pieces:
                    offsets.append(at)
                    at += len(piece)
                logprobs = {"tokens": pieces, "token_logprobs": [None if math.isnan(v) else v for v in lp[1:]],
                            "text_offset": offsets, "top_logprobs": None}
                if pieces:
                    logprobs["token_logprobs"][0] = None
            choices.append({"index": i, "text": text, "logprobs": logprobs, "finish_reason": "length"})
        return choices, sum(len(t) for t in ids)

    def _generate(self, prompts: list[str], body: dict[str, Any], max_tokens: int
                  ) -> tuple[list[dict[str, Any]], dict[str, int]]:
        stop = body.get("stop") or []
        stop = [stop] if isinstance(stop, str) else list(stop)
        seed = body.get("seed")
        choices, n_prompt, n_completion = [], 0, 0
        for i, text in enumerate(prompts):
            out = self.backend.generate(text, max_tokens, float(body.get("temperature", 1.0)),
                                        [0 if seed is None else int(seed)], stop)[0]
            choices.append({"index": i, "text": out.text, "logprobs": None,
                            "finish_reason": "stop" if out.stopped else "length"})
            n_prompt += out.prompt_tokens
            n_completion += out.completion_tokens
        return choices, {"prompt_tokens": n_prompt, "completion_tokens": n_completion,
                         "total_tokens": n_prompt + n_completion}


def _pieces(backend: Any, tokens: list[int]) -> list[str]:
    """Each token's text, such that the pieces join to the detokenised whole (SentencePiece
    spaces and multi-byte characters split over tokens land where the joined text has them)."""
    pieces, before = [], ""
    for k in range(len(tokens)):
        upto = backend.llm.detokenize(tokens[:k + 1]).decode("utf-8", errors="ignore")
        pieces.append(upto[len(before):])
        before = upto
    return pieces


def make_server(backend: Any, host: str = "127.0.0.1", port: int = 8000) -> ThreadingHTTPServer:
    logic = CompletionServer(backend)

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, *args: Any) -> None:  # quiet: a label run sends thousands
            pass

        def _send(self, code: int, payload: dict[str, Any]) -> None:
            data = json.dumps(payload).encode()
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def do_GET(self) -> None:
            if self.path.rstrip("/") in ("/v1/models", "/models"):
                self._send(200, logic.models())
            elif self.path.rstrip("/") == "/health":
                self._send(200, {"status": "ok"})
            else:
                self._send(404, {"error": {"message": f"no route {self.path}"}})

        def do_POST(self) -> None:
            if self.path.rstrip("/") not in ("/v1/completions", "/completions"):
                self._send(404, {"error": {"message": f"no route {self.path}"}})
                return
            try:
                body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))) or b"{}")
                if not isinstance(body, dict):
                    raise _BadRequest("the body must be a JSON object")
                self._send(200, logic.complete(body))
            except (_BadRequest, json.JSONDecodeError) as e:
                self._send(400, {"error": {"message": str(e), "type": "invalid_request_error"}})
            except UserError as e:  # e.g. a prompt longer than the context window
                self._send(400, {"error": {"message": str(e), "type": "invalid_request_error"}})

    server = ThreadingHTTPServer((host, port), Handler)
    server.daemon_threads = True
    return server
