"""The dataset card: ``README.md`` at a dataset's root, generated from its manifest.

Its YAML front-matter declares one Hugging Face ``datasets`` config per table that has parts
(``datasets.load_dataset(DIR, "labels")``) and the license; its prose says what the data is, how it
was made (the ``collect`` and ``label`` commands of every run and teacher), what it holds and how to
read it. It is rewritten whenever the manifest is saved and holds nothing the manifest does not
(no path, no clock), so identical datasets have identical cards.
"""

from __future__ import annotations

import contextlib
import json
import re
import shlex
from pathlib import Path
from typing import Any

from llm4marl.datasets.files import atomic_write_bytes
from llm4marl.datasets.format import LABELS, OBSERVATIONS, PART_GLOB, SCHEMA_VERSION, SCHEMAS, TABLES, TRANSCRIPTS
from llm4marl.errors import UserError

CARD = "README.md"
DEFAULT_LICENSE = "unknown"
LICENSE_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9.+_-]*$")  # an SPDX-like id: mit, cc-by-4.0, other, unknown

_WHAT = {
    OBSERVATIONS: "one row per agent per env step: the agent's view, its text c(s), admissible options, "
                  "the scripted chooser's option, the action taken, the reward",
    LABELS: "one row per (teacher, situation, agent, debate round): the teacher's distribution over the "
            "admissible options",
    TRANSCRIPTS: "one row per LLM call: prompt, response, option scores, token counts, latency",
}


def write_card(root: Path, manifest: dict[str, Any]) -> None:
    """(Re)write ``root/README.md`` atomically; a filesystem that refuses it never fails the save."""

    with contextlib.suppress(OSError):
        atomic_write_bytes(root / CARD, render_card(manifest).encode())


def check_license(license: str) -> str:
    if not LICENSE_RE.fullmatch(license):
        raise UserError(f"--license {license!r} is not a license id; use one like mit, cc-by-4.0, other or unknown.")
    return license


# -- what the card and `llm4marl datasets info` show ---------------------------------------------------
def _arg(value: Any) -> str:
    """A value as `--env-arg` parses it back (JSON, or the plain string when that is not JSON)."""
    if isinstance(value, str):
        try:
            json.loads(value)
        except json.JSONDecodeError:
            return value
    return json.dumps(value)


def _env_overrides(env: dict[str, Any]) -> dict[str, Any]:
    """The env kwargs that differ from the registered env's defaults (all of them if it is unknown)."""
    kwargs = env.get("kwargs") or {}
    try:
        from llm4marl.envs import resolve

        defaults = resolve(env["id"]).defaults
    except (UserError, KeyError):  # an env this llm4marl does not know: every kwarg is spelled out
        defaults = {}
    return {k: v for k, v in sorted(kwargs.items()) if k not in defaults or defaults[k] != v}


def collect_command(env: dict[str, Any], run: dict[str, Any]) -> str:
    """The ``llm4marl collect`` command that makes (or resumes) a run, from its manifest entry."""
    config = run.get("config") or {}
    args = ["llm4marl", "collect", "--env", env.get("id", "?"), "--episodes", str(run.get("episodes", "?")),
            "--policy", str(config.get("policy", "?")), "--seed", str(config.get("seed", "?"))]
    for key, value in _env_overrides(env).items():
        args += ["--env-arg", f"{key}={_arg(value)}"]
    for key in ("option_steps", "primitive_prob"):  # every recorded setting: exact whatever the defaults become
        if key in config:
            args += [f"--{key.replace('_', '-')}", str(config[key])]
    return shlex.join([*args, "--out", "DATA"])


def label_command(teacher: dict[str, Any]) -> str:
    """The ``llm4marl label`` command of a teacher (same teacher_id: it adds to the same labels)."""
    args = ["llm4marl", "label", "DATA"]
    if teacher.get("backend", "llama") == "openai":
        args += ["--backend", "openai", "--base-url", str(teacher.get("base_url"))]
        if teacher.get("model_name"):
            args += ["--model-name", str(teacher["model_name"])]
    elif teacher.get("model_path"):
        args += ["--model", str(teacher.get("model", "MODEL.gguf"))]
    source = str(teacher.get("prompt_source", teacher.get("prompt", "?")))
    args += ["--prompt", source.removeprefix("builtin:") if source.startswith("builtin:") else Path(source).name]
    mode = teacher.get("mode", "score")
    args += ["--mode", mode, "--rounds", str(teacher.get("rounds", "?")),
             "--aggregate", str(teacher.get("aggregate", "last"))]
    if mode == "score":
        if not teacher.get("length_norm", True):
            args.append("--no-length-norm")
        if teacher.get("order_average", 1) != 1:
            args += ["--order-average", str(teacher["order_average"])]
    else:
        args += [flag for key in ("samples", "temperature", "max_retries") if key in teacher
                 for flag in (f"--{key.replace('_', '-')}", str(teacher[key]))]
    args += ["--seed", str(teacher.get("seed", 0))]
    if "n_ctx" in teacher:
        args += ["--n-ctx", str(teacher["n_ctx"])]
    return shlex.join(args)


def runs(manifest: dict[str, Any]) -> list[dict[str, Any]]:
    """Per run, by name: episodes, created_at and its collect command."""
    env = manifest.get("env") or {}
    return [{"run": name, "episodes": run.get("episodes"), "created_at": run.get("created_at"),
             "command": collect_command(env, run)}
            for name, run in sorted((manifest.get("runs") or {}).items())]


def teachers(manifest: dict[str, Any]) -> list[dict[str, Any]]:
    """Per teacher, by id: what shapes its labels, its counts and its label command."""
    counts = (manifest.get("counts") or {}).get("labels_per_teacher") or {}
    out = []
    for tid, entry in sorted((manifest.get("teachers") or {}).items()):
        out.append({"teacher_id": tid, **{k: entry.get(k) for k in ("model", "model_sha256", "prompt", "prompt_sha256",
                                                                      "mode", "rounds", "aggregate")},
                    **{k: (counts.get(tid) or {}).get(k, 0) for k in ("contexts", "invalid_contexts", "llm_calls")},
                    "builds": builds(manifest, tid), "command": label_command(entry)})
    return out


def builds(manifest: dict[str, Any], teacher_id: str) -> dict[str, int]:
    """What scored a teacher's labels -> its contexts ("unknown": parts older than the record)."""
    out: dict[str, int] = {}
    for entry in ((manifest.get("parts") or {}).get(LABELS) or {}).values():
        if entry.get("teacher_id") == teacher_id:
            key = entry.get("build", "unknown")
            out[key] = out.get(key, 0) + entry.get("contexts", 0)
    return out


def tables_with_parts(manifest: dict[str, Any]) -> list[str]:
    parts = manifest.get("parts") or {}
    return [t for t in TABLES if parts.get(t)]


# -- rendering ---------------------------------------------------------------------------------------
def _q(text: Any) -> str:
    """A YAML double-quoted scalar (JSON strings are YAML)."""
    return json.dumps(str(text))


def _type(t: Any) -> str:
    return f"list<{t.value_type}>" if hasattr(t, "value_type") else str(t)


def _cell(value: Any) -> str:
    return "" if value is None else str(value).replace("|", "\\|").replace("\n", " ")


def _front_matter(manifest: dict[str, Any], env_id: str) -> list[str]:
    lines = ["---", f"license: {_q(manifest.get('license', DEFAULT_LICENSE))}",
             f"pretty_name: {_q(f'llm4marl {env_id}')}",
             "tags:", "- llm4marl", "- multi-agent-reinforcement-learning", "- reinforcement-learning"]
    present = tables_with_parts(manifest)
    if present:
        lines.append("configs:")
    for i, table in enumerate(present):
        lines += [f"- config_name: {table}", f"  data_files: {_q(f'{table}/{PART_GLOB}')}"]
        if i == 0:
            lines.append("  default: true")
    return [*lines, "---"]


def _counts(manifest: dict[str, Any]) -> list[str]:
    counts = manifest.get("counts") or {}
    rows = [("episodes", "episodes"), ("observation rows (agent-steps)", "observation_rows"),
            ("label rows", "labels_rows"), ("transcript rows (LLM calls)", "transcripts_rows"),
            *((f"{t} parts", f"{t}_parts") for t in TABLES)]
    return ["| what | count |", "|---|---|", *(f"| {what} | {counts.get(key, 0):,} |" for what, key in rows)]


def _collection(manifest: dict[str, Any]) -> list[str]:
    made = runs(manifest)
    if not made:
        return ["No run has been collected yet."]
    lines = ["Each run is one `llm4marl collect` command (rerunning it skips the episodes stored):", ""]
    for run in made:
        lines += [f"- `{run['run']}`: {run['episodes']} episodes, from {run['created_at']}", "",
                  "  ```bash", f"  {run['command']}", "  ```"]
    return lines


def _labelling(manifest: dict[str, Any]) -> list[str]:
    made = teachers(manifest)
    if not made:
        return ["No teacher has labelled this dataset yet (`llm4marl label DATA`)."]
    lines = ["A teacher is everything that shapes a label (model, template, mode, rounds and every other setting); "
             "its `teacher_id` is their hash and keys its rows in `labels` and `transcripts`.", "",
             "| teacher_id | model | model sha256 | template | template sha256 | mode | rounds | aggregate "
             "| contexts | invalid | LLM calls |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for t in made:
        lines.append("| " + " | ".join(_cell(t[k]) for k in (
            "teacher_id", "model", "model_sha256", "prompt", "prompt_sha256", "mode", "rounds", "aggregate",
            "contexts", "invalid_contexts", "llm_calls")) + " |")
    lines += ["", "What scored them (llama-cpp-python, CPU, kernels: scores agree to the bit on one build and CPU, "
              "and can move in the last digits across CPU families):", ""]
    for t in made:
        said = "; ".join(f"{n} contexts by `{b}`" for b, n in sorted(t["builds"].items()))
        lines += [f"- `{t['teacher_id']}`: {said}"]
    lines += ["", "The `llm4marl label` command of each (the model file named by its sha256 above):", ""]
    for t in made:
        lines += [f"- `{t['teacher_id']}`:", "", "  ```bash", f"  {t['command']}", "  ```"]
    return lines


def _tables(manifest: dict[str, Any]) -> list[str]:
    present = tables_with_parts(manifest)
    lines = []
    for table in TABLES:
        columns = ", ".join(f"`{f.name}` {_type(f.type)}" for f in SCHEMAS[table])
        state = "" if table in present else " **No parts yet**, so no `datasets` config declares it."
        lines += [f"- `{table}/` — {_WHAT[table]}.{state} Columns: {columns}.", ""]
    return lines


def _loading(manifest: dict[str, Any]) -> list[str]:
    config = LABELS if LABELS in tables_with_parts(manifest) else OBSERVATIONS
    return [
        "`DATA` is this directory. Every part is plain Parquet:", "",
        "```bash",
        f"duckdb -c \"select run, count(*) from 'DATA/{OBSERVATIONS}/{PART_GLOB}' group by run\"",
        f"python -c \"import polars as pl; print(pl.scan_parquet('DATA/{OBSERVATIONS}/{PART_GLOB}').collect())\"",
        f"python -c \"import datasets; print(datasets.load_dataset('DATA', '{config}'))\"",
        "llm4marl sql DATA \"select * from debate where changed\"   # DuckDB views over all tables",
        "llm4marl datasets verify DATA                            # every part whole, checksums as listed",
        "```",
    ]


def render_card(manifest: dict[str, Any]) -> str:
    """The card's text: a pure function of the manifest."""
    env = manifest.get("env") or {}
    env_id = str(env.get("id", "?"))
    missing = sorted(set(TABLES) - set(tables_with_parts(manifest)))
    configs = (f" Tables with no part yet ({', '.join(missing)}) are not declared as configs." if missing else "")
    lines = [
        *_front_matter(manifest, env_id), "",
        f"# llm4marl dataset: {env_id}", "",
        "<!-- Generated by llm4marl from manifest.json whenever the dataset changes: edits here are overwritten. "
        "Set the license with `llm4marl datasets card DATA --license ID`. -->", "",
        "Rollouts of an exploratory policy in a multi-agent gridworld, and (if labelled) an LLM teacher's "
        "distribution over each agent's high-level options, for distilling an LLM policy prior into MARL "
        "(llm4marl).", "",
        "## Environment", "",
        f"- env id: `{env_id}`",
        f"- env kwargs: `{json.dumps(env.get('kwargs') or {}, sort_keys=True)}`",
        f"- option vocabulary: {len(manifest.get('option_vocabulary') or [])} options (listed in `manifest.json`)",
        f"- text version: {manifest.get('text_version', 1)} (`llm4marl collect --text`)",
        f"- schema version: {manifest.get('schema_version', SCHEMA_VERSION)} (the llm4marl dataset format)",
        f"- license: {manifest.get('license', DEFAULT_LICENSE)}",
        f"- created by {manifest.get('created_by', '?')} at {manifest.get('created_at', '?')}", "",
        "## How it was collected", "", *_collection(manifest), "",
        "## How it was labelled", "", *_labelling(manifest), "",
        "## What it holds", "", *_counts(manifest), "",
        "## Tables", "",
        f"Each table is a directory of Parquet parts (`{PART_GLOB}`), each listed in `manifest.json` with its row "
        f"count and sha256.{configs}", "", *_tables(manifest),
        "## How to load it", "", *_loading(manifest), "",
    ]
    return "\n".join(lines)
