"""DuckDB over a dataset: one view per table, plus ``debate``.

- ``observations``, ``labels``, ``transcripts``: the parts as they are (an empty table of the right
  columns when a stage has not run yet);
- ``debate``: one row per (teacher, context, agent) with the agent's choice in every round side by
  side: ``choices`` (a list, round 1 first), ``first_choice``, ``last_choice``, ``changed``. "Where did
  debate change an agent's mind" is ``select * from debate where changed``.
"""

from __future__ import annotations

import duckdb
import pyarrow as pa

from llm4marl.datasets.format import SCHEMAS, TABLES
from llm4marl.datasets.store import Dataset, sql_string
from llm4marl.errors import UserError

DEBATE_VIEW = """
create or replace view debate as
select teacher_id, context_id, agent, any_value(text) as text,
       list(choice order by round) as choices,
       arg_min(choice, round) as first_choice,
       arg_max(choice, round) as last_choice,
       arg_min(choice, round) <> arg_max(choice, round) as changed,
       count(*) as rounds
from labels group by teacher_id, context_id, agent
"""


def connect(dataset: Dataset) -> duckdb.DuckDBPyConnection:
    """An in-memory DuckDB connection with the dataset's views."""
    con = duckdb.connect(":memory:")
    for table in TABLES:
        paths = dataset.part_paths(table)
        if paths:
            files = ", ".join(sql_string(p) for p in paths)
            con.execute(f"create view {table} as select * from read_parquet([{files}])")
        else:
            con.register(f"_empty_{table}", pa.Table.from_pylist([], schema=SCHEMAS[table]))
            con.execute(f"create table {table} as select * from _empty_{table}")
            con.unregister(f"_empty_{table}")
    con.execute(DEBATE_VIEW)
    return con


def describe_views(con: duckdb.DuckDBPyConnection) -> list[tuple[str, str]]:
    """(view, its columns) for every view."""
    rows = con.execute("""select table_name, string_agg(column_name || ' ' || data_type, ', ' order by ordinal_position)
                          from information_schema.columns group by table_name order by table_name""").fetchall()
    return [(name, cols) for name, cols in rows]


def query(dataset: Dataset, sql: str) -> pa.Table:
    con = connect(dataset)
    try:
        return con.sql(sql).to_arrow_table()
    except duckdb.Error as e:
        raise UserError(f"DuckDB: {e}".replace("\n", " ")) from None
