"""External check of an extracted dataset with pyarrow and DuckDB.

Usage: check_dataset.py RUN_DIR EPISODES_DIR

Reads experiences.parquet, episodes.parquet and dataset.json with pyarrow and DuckDB, checks the
documented columns and types, one row per logged push, heightmaps equal to the MCAP logs' (decoded
with the official mcap readers), and is_first / is_last / terminated / truncated consistent with
episodes.parquet, and every reward recomputed here with numpy from the logged heightmaps and the
documented formulas (Eqs. 1-3: c_t, R^c, d^M before and after, R^d, R^box, the floor rule, R^p),
with new_in_box and new_on_floor taken from the logs' /outcome messages. Prints a JSON summary;
exits non-zero on any problem.
"""

import json
import os
import sys

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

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


def mcap_log(path):
    """The /heightmap maps and, per step, the /outcome's (new_in_box, new_on_floor), read in one
    pass with CRCs validated."""
    maps, outcomes = [], []
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(topics=["/heightmap", "/outcome"]):
            if channel.topic == "/heightmap":
                maps.append(np.frombuffer(decoded.data, dtype="<f4"))
            else:
                outcomes.append((decoded.step, decoded.new_in_box, decoded.new_on_floor))
    return maps, [(box, floor) for _, box, floor in sorted(outcomes)]


class Rewards:
    """The paper's rewards (Sec. II-C) from dataset.json's geometry, written from the formulas."""

    def __init__(self, info):
        r = info["rewards"]
        self.res = info["resolution"]
        pixel = info["workspace_side_m"] / self.res
        self.change_threshold = np.float32(r["change_threshold_m"])
        # tau_mask is given in 224-scale pixels (2 mm each), scaled by the pixel area.
        self.tau_mask = r["tau_mask_px_224"] * (r["distance_unit_m"] / pixel) ** 2
        self.box_reward = r["box_reward"]
        self.to_paper_px = pixel / r["distance_unit_m"]
        # Object pixels: centre on the table top and above it by the object threshold.
        half_ws, half_table = info["workspace_side_m"] / 2, info["table_side_m"] / 2
        centres = (np.arange(self.res) + 0.5) * pixel - half_ws
        on_table = (centres >= -half_table - 1e-12) & (centres <= half_table + 1e-12)
        self.on_table = on_table[:, None] & on_table[None, :]
        self.object_height = np.float32(info["table_height_m"]) + np.float32(r["object_threshold_m"])
        self.rows, self.cols = np.meshgrid(np.arange(self.res, dtype=np.float64), np.arange(self.res, dtype=np.float64), indexing="ij")

    def change_pixels(self, before, after):
        return int(np.count_nonzero(np.abs(before - after) >= self.change_threshold))

    def mean_distance(self, heightmap, u, v):
        objects = self.on_table & (heightmap.reshape(self.res, self.res) > self.object_height)
        if not objects.any():
            return float("nan")
        d = np.sqrt((self.cols[objects] - u) ** 2 + (self.rows[objects] - v) ** 2)
        return d.mean() * self.to_paper_px

    def transition(self, before, after, d0, d1, new_in_box, new_on_floor):
        """The rewards of one push, with d^M of both maps given (each map of an episode is the
        "after" of one push and the "before" of the next)."""
        c = self.change_pixels(before, after)
        r_dist = 0.0 if np.isnan(d0) or np.isnan(d1) else max(d0 - d1, 0.0)
        r_box = self.box_reward * new_in_box
        return {
            "change_pixels": c,
            "reward_change": 1.0 if c >= self.tau_mask else 0.0,
            "mean_dist": d0,
            "next_mean_dist": d1,
            "reward_dist": r_dist,
            "reward_box": r_box,
            "reward_push": 0.0 if new_on_floor > 0 else r_dist + r_box,
        }


def close(got, wanted):
    """Equal for counts; within float32 rounding of the table's values (computed in f64 and stored
    as f32), NaN matching NaN."""
    if np.isnan(wanted) or np.isnan(got):
        return np.isnan(wanted) and np.isnan(got)
    return abs(got - wanted) <= 1e-4 * max(1.0, abs(wanted))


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
    rewards = Rewards(info)
    columns = {name: experiences.column(name).to_numpy() for name in (
        "new_in_box", "new_on_floor", "change_pixels", "reward_change", "mean_dist",
        "next_mean_dist", "reward_dist", "reward_box", "reward_push")}
    checked = {"rewards_recomputed": 0, "with_change": 0, "with_distance_reward": 0, "into_box": 0, "onto_floor": 0}
    for record in episodes.to_pylist():
        path = os.path.join(episodes_dir, record["source_file"])
        maps, outcomes = mcap_log(path)
        if len(maps) != record["length"] + 1:
            fail(f"{record['source_file']}: {len(maps)} heightmaps for {record['length']} pushes")
        # The episode table keeps p_box at full precision (the experience table as float32).
        distances = [rewards.mean_distance(m, record["box_u"], record["box_v"]) for m in maps]
        if len(outcomes) != record["length"]:
            fail(f"{record['source_file']}: {len(outcomes)} /outcome messages for {record['length']} pushes")
        rows_of = np.nonzero(ep_col == record["episode_index"])[0]
        for r in rows_of:
            t = step_col[r]
            if not (np.array_equal(hm[r], maps[t]) and np.array_equal(nxt[r], maps[t + 1])):
                fail(f"row {r}: heightmaps differ from {record['source_file']} step {t}")
            in_box, on_floor = outcomes[t]
            if (columns["new_in_box"][r], columns["new_on_floor"][r]) != (in_box, on_floor):
                fail(f"row {r}: new_in_box / new_on_floor are {columns['new_in_box'][r]} / {columns['new_on_floor'][r]}, "
                     f"the log's /outcome of step {t} says {in_box} / {on_floor}")
            wanted = rewards.transition(maps[t], maps[t + 1], distances[t], distances[t + 1], in_box, on_floor)
            for name, value in wanted.items():
                got = float(columns[name][r])
                if not close(got, value):
                    fail(f"row {r} ({record['source_file']} step {t}): {name} is {got}, recomputed {value}")
            checked["rewards_recomputed"] += 1
            checked["with_change"] += int(wanted["reward_change"] > 0)
            checked["with_distance_reward"] += int(wanted["reward_dist"] > 0)
            checked["into_box"] += int(in_box > 0)
            checked["onto_floor"] += int(on_floor > 0)
    print(json.dumps({"rows": experiences.num_rows, "episodes": episodes.num_rows, "resolution": res, **checked}))


if __name__ == "__main__":
    main()
