"""Prints a Parquet table's rows and its `pushbox` key-value metadata as JSON (read with pyarrow)."""

import json
import sys

import pyarrow.parquet as pq

table = pq.read_table(sys.argv[1])
metadata = pq.ParquetFile(sys.argv[1]).metadata.metadata or {}
print(
    json.dumps(
        {
            "columns": table.column_names,
            "rows": table.to_pylist(),
            "pushbox": json.loads(metadata[b"pushbox"]) if b"pushbox" in metadata else None,
        }
    )
)
