"""`llm4marl sql`: the views, the debate view, the output formats."""

from __future__ import annotations

import csv
import io
import json
import shutil

from typer.testing import CliRunner

from llm4marl.cli import app
from llm4marl.datasets.store import Dataset
from llm4marl.datasets.views import connect, query

runner = CliRunner()


def test_views_exist_even_before_labels(small_dataset):
    con = connect(Dataset.open(small_dataset))
    assert con.sql("select count(*) from labels").fetchall()[0][0] == 0
    assert con.sql("select count(*) from debate").fetchall()[0][0] == 0
    assert con.sql("select count(*) from observations").fetchall()[0][0] > 0


def test_no_query_lists_the_views(small_dataset):
    result = runner.invoke(app, ["sql", str(small_dataset)])
    assert result.exit_code == 0
    for view in ("observations", "labels", "transcripts", "debate"):
        assert view in result.output


def test_formats(small_dataset):
    q = "select agent, count(*) as n from observations group by agent order by agent"
    as_csv = runner.invoke(app, ["sql", str(small_dataset), q, "--format", "csv"])
    rows = list(csv.DictReader(io.StringIO(as_csv.output)))
    assert [r["agent"] for r in rows] == ["0", "1"]
    as_json = runner.invoke(app, ["sql", str(small_dataset), q, "-f", "json"])
    assert [r["agent"] for r in json.loads(as_json.output)] == [0, 1]
    as_table = runner.invoke(app, ["sql", str(small_dataset), q])
    assert as_table.exit_code == 0 and "agent" in as_table.output
    bad = runner.invoke(app, ["sql", str(small_dataset), "select nope from observations"])
    assert bad.exit_code == 2 and "DuckDB" in bad.output and "Traceback" not in bad.output


def test_debate_view_shows_changed_minds(small_dataset, tmp_path):
    """Hand-written labels: agent 0 changes its mind between rounds, agent 1 does not."""
    import pyarrow as pa

    from llm4marl.datasets.format import LABEL_SCHEMA, LABELS

    data = tmp_path / "d"
    shutil.copytree(small_dataset, data)
    dataset = Dataset.open(data)
    rows = []
    for agent, choices in ((0, ["explore", "open red door"]), (1, ["wait", "wait"])):
        for r, choice in enumerate(choices, start=1):
            rows.append({"context_id": "c" * 16, "agent": agent, "round": r, "options": ["explore", "open red door",
                         "wait"], "probs": [0.2, 0.5, 0.3], "choice": choice, "valid": True, "text": "t",
                         "mode": "score", "teacher_id": "a" * 12, "model": "m", "model_sha256": "s",
                         "prompt_sha256": "p", "created_at": "now"})
    dataset.write_part(LABELS, "part-aaaaaaaaaaaa-0.parquet", pa.Table.from_pylist(rows, schema=LABEL_SCHEMA))
    changed = query(Dataset.open(data), "select agent, choices, first_choice, last_choice from debate where changed")
    assert changed.to_pylist() == [{"agent": 0, "choices": ["explore", "open red door"], "first_choice": "explore",
                                    "last_choice": "open red door"}]


def test_table_output_shows_lists(small_dataset):
    result = runner.invoke(app, ["sql", str(small_dataset), "select ['open red door', 'wait'] as choices"])
    assert "[open red door, wait]" in result.output
