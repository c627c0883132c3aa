"""External check of an extracted dataset with pyarrow and DuckDB.

Usage: check_dataset.py RUN_DIR EPISODES_DIR

Reads experiences.parquet, episodes.parquet and dataset.json with pyarrow and DuckDB, checks the
documented columns and types, one row per logged push, heightmaps equal to the MCAP logs' (decoded
with the official mcap readers), and is_first / is_last / terminated / truncated consistent with
episodes.parquet. Prints a JSON summary; exits non-zero on any problem.
"""

import json
import os
import sys

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from mcap.reader import make_reader
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

EXPERIENCE_COLUMNS = {
    "index": pa.uint64(), "episode_index": pa.uint32(), "step": pa.uint32(),
    "is_first": pa.bool_(), "is_last": pa.bool_(), "terminated": pa.bool_(), "truncated": pa.bool_(),
    "box_u": pa.float32(), "box_v": pa.float32(), "box_side": pa.uint8(), "box_width_m": pa.float32(),
    "action_rot": pa.uint8(), "action_row": pa.uint16(), "action_col": pa.uint16(),
    "action_source": pa.dictionary(pa.uint8(), pa.string()),
    "change_pixels": pa.uint32(), "reward_change": pa.float32(), "mean_dist": pa.float32(),
    "next_mean_dist": pa.float32(), "reward_dist": pa.float32(), "new_in_box": pa.uint8(),
    "new_on_floor": pa.uint8(), "reward_box": pa.float32(), "reward_push": pa.float32(),
}
EPISODE_COLUMNS = [
    "episode_index", "seed", "first_index", "length", "box_side", "box_offset_m", "box_width_m",
    "box_u", "box_v", "block_shapes", "end_reason", "n_in_box", "n_on_floor", "n_left_on_table",
    "source_file", "source_sha256",
]


def fail(problem):
    print(problem, file=sys.stderr)
    sys.exit(1)


def mcap_heightmaps(path):
    maps = []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f, validate_crcs=True).iter_messages(topics=["/heightmap"]):
            image = RawImage()
            image.ParseFromString(message.data)
            maps.append(np.frombuffer(image.data, dtype="<f4"))
    return maps


def main():
    run, episodes_dir = sys.argv[1], sys.argv[2]
    experiences = pq.read_table(os.path.join(run, "experiences.parquet"))
    episodes = pq.read_table(os.path.join(run, "episodes.parquet"))
    info = json.load(open(os.path.join(run, "dataset.json")))
    res = info["resolution"]
    schema = experiences.schema
    for name, wanted in EXPERIENCE_COLUMNS.items():
        if schema.field(name).type != wanted:
            fail(f"experiences.{name} is {schema.field(name).type}, expected {wanted}")
    for name in ("heightmap", "next_heightmap"):
        t = schema.field(name).type
        if not (pa.types.is_fixed_size_list(t) and t.list_size == res * res and t.value_type == pa.float32()):
            fail(f"experiences.{name} is {t}, expected fixed_size_list<float>[{res * res}]")
        meta = schema.field(name).metadata or {}
        if meta.get(b"pushbox.shape") != f"[{res}, {res}]".encode():
            fail(f"experiences.{name} lacks its shape metadata: {meta}")
    if [f.name for f in episodes.schema] != EPISODE_COLUMNS:
        fail(f"episodes.parquet columns are {[f.name for f in episodes.schema]}")
    kv = pq.read_metadata(os.path.join(run, "experiences.parquet")).metadata
    provenance = json.loads(kv[b"pushbox"])
    if len(provenance["inputs"]) != episodes.num_rows:
        fail("the provenance does not list every input")

    # DuckDB reads the same files with plain SQL.
    con = duckdb.connect()
    exp_path = os.path.join(run, "experiences.parquet").replace("'", "''")
    ep_path = os.path.join(run, "episodes.parquet").replace("'", "''")
    rows = con.execute(f"select count(*), sum(reward_change), sum(case when new_on_floor > 0 then 1 else 0 end) from '{exp_path}'").fetchone()
    if rows[0] != experiences.num_rows or rows[0] != info["total_pushes"]:
        fail(f"DuckDB counts {rows[0]} rows, pyarrow {experiences.num_rows}, dataset.json {info['total_pushes']}")
    if int(rows[1]) != info["table_i"]["leading_to_changes"] or rows[2] != info["table_i"]["with_object_on_floor"]:
        fail("Table I in dataset.json disagrees with the table")
    joined = con.execute(
        f"select e.episode_index, count(*), min(x.step), max(x.step), sum(x.is_first::int), sum(x.is_last::int), "
        f"sum(x.terminated::int), sum(x.truncated::int), any_value(e.length), any_value(e.first_index), min(x.index), "
        f"any_value(e.end_reason) from '{exp_path}' x join '{ep_path}' e using (episode_index) group by e.episode_index order by 1"
    ).fetchall()
    for ep, n, lo, hi, first, last, term, trunc, length, first_index, min_index, reason in joined:
        if n != length or lo != 0 or hi != length - 1 or first != 1 or last != 1 or first_index != min_index:
            fail(f"episode {ep}: rows and episodes.parquet disagree")
        if reason == "table_empty" and (term != 1 or trunc != 0):
            fail(f"episode {ep} emptied the table but terminated/truncated are {term}/{trunc}")
        if reason == "max_pushes" and (term != 0 or trunc != 1):
            fail(f"episode {ep} was cut but terminated/truncated are {term}/{trunc}")
    if len(joined) != episodes.num_rows:
        fail("some episodes have no rows")

    # Heightmaps equal the logs', row for row.
    hm = experiences.column("heightmap").combine_chunks().flatten().to_numpy().reshape(-1, res * res)
    nxt = experiences.column("next_heightmap").combine_chunks().flatten().to_numpy().reshape(-1, res * res)
    ep_col = experiences.column("episode_index").to_numpy()
    step_col = experiences.column("step").to_numpy()
    for record in episodes.to_pylist():
        maps = mcap_heightmaps(os.path.join(episodes_dir, record["source_file"]))
        if len(maps) != record["length"] + 1:
            fail(f"{record['source_file']}: {len(maps)} heightmaps for {record['length']} pushes")
        rows_of = np.nonzero(ep_col == record["episode_index"])[0]
        for r in rows_of:
            t = step_col[r]
            if not (np.array_equal(hm[r], maps[t]) and np.array_equal(nxt[r], maps[t + 1])):
                fail(f"row {r}: heightmaps differ from {record['source_file']} step {t}")
    print(json.dumps({"rows": experiences.num_rows, "episodes": episodes.num_rows, "resolution": res}))


if __name__ == "__main__":
    main()
