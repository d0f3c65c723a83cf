"""The SQL a user hands the catalog (`r2lpl sql`, `Catalog.query`): which tables a query reads
(so a session makes only the views it needs), and a result as JSON or CSV."""

from __future__ import annotations

import contextlib
import csv
import datetime
import functools
import io
import json
from typing import Iterator, Sequence

import duckdb
import pyarrow as pa

from r2lpl import jsonable
from r2lpl.storage import catalog_file as file_lib

READ_STATEMENTS = ("SELECT", "EXPLAIN")  # DESCRIBE, SHOW, SUMMARIZE, FROM, VALUES parse as SELECT


def table_names(statements: Sequence[duckdb.Statement]) -> set[str] | None:
    """The lower-case names of the tables and views ``statements`` read, without catalog or schema
    (names in string literals or comments, and CTE names, are not among them); None where DuckDB
    cannot tell, or for a statement that is not a query (the caller then attaches everything)."""
    names: set[str] = set()
    for st in statements:
        found = _statement_table_names(st.query) if st.type.name in READ_STATEMENTS else None
        if found is None:  # USE, SET, ...: their effect on name resolution is not in the names
            return None
        names |= found
    return names


@functools.lru_cache(maxsize=1024)  # a reader repeats its queries (the report, a notebook's loop)
def _statement_table_names(sql: str) -> frozenset[str] | None:
    with contextlib.closing(file_lib.get_engine().db.cursor()) as cur:
        try:
            found = duckdb.get_table_names(sql, connection=cur)
        except duckdb.Error:
            # get_table_names binds the statement over placeholder tables, which DuckDB cannot do
            # for a prepared parameter ($run) or a USING join (2.0: "Unexpected prepared
            # parameter", "Column ... does not exist on left side of join"): read the parse tree.
            found = _parsed_table_names(cur, sql)
    return None if found is None else frozenset(n.lower() for n in found)


def _parsed_table_names(cur: duckdb.DuckDBPyConnection, sql: str) -> set[str] | None:
    """The tables one SELECT statement reads, from its parse tree (``json_serialize_sql``: parsed,
    never bound); a name that a CTE in scope defines is the CTE. None for other statements."""
    try:
        tree = json.loads(cur.execute("SELECT json_serialize_sql($sql)", {"sql": sql}).fetchall()[0][0])
    except duckdb.Error:
        return None
    if tree.get("error"):
        return None  # "Only SELECT statements can be serialized" (EXPLAIN, PIVOT, ...)
    found: set[str] = set()

    def walk(node: object, ctes: frozenset[str]) -> None:
        if isinstance(node, list):
            for v in node:
                walk(v, ctes)
            return
        if not isinstance(node, dict):
            return
        if node.get("cte_map"):
            ctes = ctes | {e["key"].lower() for e in node["cte_map"].get("map", [])}
        if node.get("type") in ("BASE_TABLE", "SHOW_REF") and node.get("table_name"):
            name = node["table_name"].strip('"')
            if node.get("schema_name") or node.get("catalog_name") or name.lower() not in ctes:
                found.add(name)
        for v in node.values():
            walk(v, ctes)

    walk(tree.get("statements", []), frozenset())
    return found


# --- output formats for `r2lpl sql` ---------------------------------------------------------

def _plain(value: object) -> object:
    """A JSON-ready value: NaN/inf become null (JSON has no NaN), times ISO 8601, others their str.
    (Dict keys stay as they are: Arrow's rows and structs have str keys.)"""
    return jsonable.nan_to_null(value, _plain_leaf)


def _plain_leaf(value: object) -> object:
    if isinstance(value, (str, int, bool)) or value is None:
        return value
    if isinstance(value, (datetime.datetime, datetime.date, datetime.time)):
        return value.isoformat()
    return str(value)


def _rows(table: pa.Table) -> Iterator[tuple]:
    # Column-wise: a join can return two columns of one name, which row dicts would merge.
    return zip(*(col.to_pylist() for col in table.columns))


def to_json(table: pa.Table) -> str:
    """A JSON array of row objects."""
    names = table.column_names
    return json.dumps([{k: _plain(v) for k, v in zip(names, row)} for row in _rows(table)])


def to_csv(table: pa.Table) -> str:
    """RFC 4180 CSV with a header; lists and structs as JSON, NULL as the empty field."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(table.column_names)
    for row in _rows(table):
        writer.writerow(["" if v is None else json.dumps(_plain(v)) if isinstance(v, (list, dict)) else _plain(v)
                         for v in row])
    return buf.getvalue()
