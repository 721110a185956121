"""Parquet tables: the store's tabular format, written atomically with a little metadata."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from storage.atomic import atomic_path


def _to_arrow(data) -> pa.Table:
    if isinstance(data, pa.Table):
        return data
    if isinstance(data, dict):
        cols = {}
        for k, v in data.items():
            if isinstance(v, np.ndarray) and v.ndim > 1:
                cols[k] = pa.array(list(v))
            else:
                cols[k] = v if isinstance(v, pa.Array) else pa.array(np.asarray(v) if isinstance(v, np.ndarray) else v)
        return pa.table(cols)
    if isinstance(data, list):  # list of row dicts
        return pa.Table.from_pylist(data)
    if hasattr(data, "to_arrow"):
        return data.to_arrow()
    raise TypeError(f"cannot write {type(data).__name__} as a table")


def write_table(path: str | os.PathLike, data, meta: dict | None = None, schema: pa.Schema | None = None) -> Path:
    """Write a dict of columns, list of rows or Arrow table to Parquet (zstd), atomically."""
    path = Path(path)
    table = _to_arrow(data) if not (isinstance(data, list) and not data and schema is not None) else schema.empty_table()
    if schema is not None and len(table):
        table = table.cast(schema)
    if meta:
        existing = table.schema.metadata or {}
        table = table.replace_schema_metadata({**existing, b"roadhealth": json.dumps(meta, sort_keys=True).encode()})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return path


def read_table(path: str | os.PathLike) -> pa.Table:
    return pq.read_table(path)


def read_rows(path: str | os.PathLike) -> list[dict]:
    return read_table(path).to_pylist()


def table_meta(path: str | os.PathLike) -> dict:
    md = pq.read_schema(path).metadata or {}
    raw = md.get(b"roadhealth")
    return json.loads(raw) if raw else {}
