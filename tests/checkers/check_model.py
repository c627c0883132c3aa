"""Reads a pushbox model directory with PyPI's safetensors and pyarrow (as a PyTorch user would)
and prints what it found as JSON: tensor names, shapes and dtypes, the header metadata, and the
metrics table's columns and rows."""

import json
import sys

import pyarrow.parquet as pq
from safetensors import safe_open
from safetensors.numpy import load_file


def main(model_dir: str) -> None:
    weights_path = f"{model_dir}/weights.safetensors"
    tensors = load_file(weights_path)
    with safe_open(weights_path, framework="numpy") as f:
        metadata = f.metadata()
    metrics = pq.read_table(f"{model_dir}/metrics.parquet")
    finite = all(bool((abs(t) < float("inf")).all()) for t in tensors.values())
    print(
        json.dumps(
            {
                "tensors": {name: list(t.shape) for name, t in sorted(tensors.items())},
                "dtypes": sorted({str(t.dtype) for t in tensors.values()}),
                "all_finite": finite,
                "metadata": metadata,
                "metrics_columns": metrics.column_names,
                "metrics": metrics.to_pylist(),
            }
        )
    )


if __name__ == "__main__":
    main(sys.argv[1])
