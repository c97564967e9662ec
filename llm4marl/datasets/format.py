"""The on-disk dataset format, schema v1: the contract between the stages.

A dataset is a directory a user can tar, copy or publish::

    DATA/
      manifest.json                 schema_version, env id + kwargs, option vocabulary, runs, counts
      observations/part-*.parquet   one row per agent-step (OBSERVATIONS below)
      labels/part-*.parquet         teacher distributions (stage two)
      transcripts/part-*.parquet    every LLM call (stage two)

Parts are plain Parquet (``duckdb -c "select count(*) from 'DATA/observations/*.parquet'"``), each
written under a temporary name and renamed, so only whole parts ever exist.
"""

from __future__ import annotations

import re

import pyarrow as pa

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
OBSERVATIONS, LABELS, TRANSCRIPTS = "observations", "labels", "transcripts"
TABLES = (OBSERVATIONS, LABELS, TRANSCRIPTS)
PART_GLOB = "part-*.parquet"
PART_NAME_RE = re.compile(r"^part-[A-Za-z0-9_.-]+\.parquet$")  # every part name this tool writes
TMP_SUFFIX = ".tmp"

#: Observation parts hold whole episodes of one run: ``part-{run}-e{first:06d}-{last:06d}.parquet``.
OBSERVATION_PART = "part-{run}-e{first:06d}-{last:06d}.parquet"
OBSERVATION_PART_RE = re.compile(r"^part-(?P<run>.+)-e(?P<first>\d+)-(?P<last>\d+)\.parquet$")
RUN_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")

#: One row per agent per env step: the state the agent was in, what it did, what followed.
OBSERVATION_SCHEMA = pa.schema([
    pa.field("run", pa.string(), nullable=False),          # collect run: "{policy}-s{seed}"
    pa.field("episode", pa.int32(), nullable=False),       # episode index within the run
    pa.field("step", pa.int32(), nullable=False),          # env step within the episode, from 0
    pa.field("agent", pa.int8(), nullable=False),          # agent index (PettingZoo agent_{i}; text says i+1)
    pa.field("env_id", pa.string(), nullable=False),
    pa.field("seed", pa.int64(), nullable=False),          # the episode's reset seed
    pa.field("obs", pa.binary(), nullable=False),          # uint8 view x view x 3 image, C order
    pa.field("direction", pa.int8(), nullable=False),      # 0 right, 1 down, 2 left, 3 up
    pa.field("carrying", pa.string()),                     # "red key", or null for nothing
    pa.field("text", pa.string(), nullable=False),         # c(s), the agent's text
    pa.field("context_id", pa.string(), nullable=False),   # sha256 of the joint text, 16 hex
    pa.field("options", pa.list_(pa.string()), nullable=False),  # admissible options
    pa.field("oracle_option", pa.string(), nullable=False),      # the scripted chooser's option
    pa.field("option", pa.string()),                       # the behaviour policy's option (null: none)
    pa.field("action", pa.int8(), nullable=False),         # primitive action taken (0..6)
    pa.field("reward", pa.float32(), nullable=False),      # reward that followed
    pa.field("terminated", pa.bool_(), nullable=False),
    pa.field("truncated", pa.bool_(), nullable=False),
], metadata={"llm4marl.schema_version": str(SCHEMA_VERSION)})

#: Label and transcript parts of one labelling batch share a name: ``part-{teacher_id}-{batch}.parquet``.
LABEL_PART = "part-{teacher}-{batch}.parquet"
LABEL_PART_RE = re.compile(r"^part-(?P<teacher>[0-9a-f]{12})-(?P<batch>[0-9a-f]+)\.parquet$")

#: One row per (joint situation, agent, debate round): the teacher's distribution there.
LABEL_SCHEMA = pa.schema([
    pa.field("context_id", pa.string(), nullable=False),
    pa.field("agent", pa.int8(), nullable=False),
    pa.field("round", pa.int8(), nullable=False),          # debate round, from 1
    pa.field("options", pa.list_(pa.string()), nullable=False),
    pa.field("probs", pa.list_(pa.float64()), nullable=False),  # Pr_LLM(option), sums to 1
    pa.field("choice", pa.string(), nullable=False),       # the most probable option
    pa.field("valid", pa.bool_(), nullable=False),         # sample mode: False = no valid reply, uniform
    pa.field("text", pa.string(), nullable=False),         # the agent's c(s)
    pa.field("mode", pa.string(), nullable=False),         # score | sample
    pa.field("teacher_id", pa.string(), nullable=False),   # hash of everything that shapes a label
    pa.field("model", pa.string(), nullable=False),
    pa.field("model_sha256", pa.string(), nullable=False),
    pa.field("prompt_sha256", pa.string(), nullable=False),
    pa.field("created_at", pa.string(), nullable=False),
], metadata={"llm4marl.schema_version": str(SCHEMA_VERSION)})

#: One row per LLM call.
TRANSCRIPT_SCHEMA = pa.schema([
    pa.field("call_id", pa.string(), nullable=False),
    pa.field("context_id", pa.string(), nullable=False),
    pa.field("agent", pa.int8(), nullable=False),
    pa.field("round", pa.int8(), nullable=False),
    pa.field("prompt", pa.string(), nullable=False),
    pa.field("response", pa.string(), nullable=False),      # generated text (score mode: the reasoning)
    pa.field("option_scores", pa.list_(pa.float64())),      # score mode: log-likelihood per option
    pa.field("parsed", pa.string()),                        # sample mode: the option read from the reply
    pa.field("prompt_tokens", pa.int32(), nullable=False),
    pa.field("completion_tokens", pa.int32(), nullable=False),
    pa.field("latency_s", pa.float64(), nullable=False),
    pa.field("seed", pa.int64(), nullable=False),
    pa.field("teacher_id", pa.string(), nullable=False),
], metadata={"llm4marl.schema_version": str(SCHEMA_VERSION)})

SCHEMAS = {OBSERVATIONS: OBSERVATION_SCHEMA, LABELS: LABEL_SCHEMA, TRANSCRIPTS: TRANSCRIPT_SCHEMA}
