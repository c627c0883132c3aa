"""Independent check of a dataset's counterfactual probes (probes.parquet) with pyarrow, numpy and
DuckDB.

Usage: check_probes.py DATASET_DIR EPISODES_DIR. Every probe row is joined to the experience row of
the state it probes (by `index`) and its rewards are recomputed with numpy from the documented
formulas (schemas/README.md): the change count and R^c from the state's HM1 and the probe's HM1
after, the mean object distances d^M and R^d to p_box, R^box and R^p with the floor rule. The probe
maps and outcomes are compared with the logs' /probe messages read by the official mcap reader.
Prints a JSON summary; exits non-zero on any disagreement.
"""

import json
import os
import sys

import duckdb
import numpy as np
import pyarrow.parquet as pq
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def fail(problem):
    print(problem, file=sys.stderr)
    sys.exit(1)


def mean_distance(hm, box_u, box_v, info):
    res = info["resolution"]
    side = info["workspace_side_m"]
    pixel = side / res
    half = info["table_side_m"] / 2
    centres = -side / 2 + (np.arange(res) + 0.5) * pixel
    on_table = (centres >= -half) & (centres <= half)
    mask = np.zeros((res, res), dtype=bool)
    mask[np.ix_(on_table, on_table)] = True
    objects = mask & (hm.reshape(res, res) > np.float32(info["table_height_m"]) + np.float32(info["rewards"]["object_threshold_m"]))
    rows, cols = np.nonzero(objects)
    if len(rows) == 0:
        return float("nan")
    d = np.sqrt((cols - box_u) ** 2 + (rows - box_v) ** 2).mean()
    return d * pixel / info["rewards"]["distance_unit_m"]


def main():
    dataset, episodes = sys.argv[1], sys.argv[2]
    info = json.load(open(os.path.join(dataset, "dataset.json")))
    rewards = info["rewards"]
    probes = pq.read_table(os.path.join(dataset, "probes.parquet")).to_pylist()
    experiences = {r["index"]: r for r in pq.read_table(os.path.join(dataset, "experiences.parquet")).to_pylist()}
    logged = {}
    for name in sorted(os.listdir(episodes)):
        if not name.endswith(".mcap"):
            continue
        with open(os.path.join(episodes, name), "rb") as f:
            reader = make_reader(f, decoder_factories=[DecoderFactory()])
            episode = int({m.name: dict(m.metadata) for m in reader.iter_metadata()}["episode"]["episode_index"])
            for _, channel, _, probe in reader.iter_decoded_messages(topics=["/probe"]):
                logged[(episode, probe.step, probe.probe)] = probe
    if len(logged) != len(probes):
        fail(f"{len(probes)} probe rows but {len(logged)} /probe messages")
    for p in probes:
        e = experiences[p["index"]]
        if (e["episode_index"], e["step"]) != (p["episode_index"], p["step"]):
            fail(f"probe row {p['index']}/{p['probe']} points at the wrong experience")
        message = logged[(p["episode_index"], p["step"], p["probe"])]
        before = np.asarray(e["heightmap"], dtype=np.float32)
        after = np.asarray(p["next_heightmap"], dtype=np.float32)
        if after.tobytes() != message.heightmap:
            fail(f"probe {p['index']}/{p['probe']}: the table's map is not the logged one")
        if (p["action_rot"], p["action_row"], p["action_col"]) != (message.push.rotation, message.push.row, message.push.col):
            fail(f"probe {p['index']}/{p['probe']}: the action is not the logged one")
        if (p["new_in_box"], p["new_on_floor"]) != (message.outcome.new_in_box, message.outcome.new_on_floor):
            fail(f"probe {p['index']}/{p['probe']}: the outcome is not the logged one")
        change = int((np.abs(before - after) >= np.float32(rewards["change_threshold_m"])).sum())
        r_change = 1.0 if change >= rewards["tau_mask_px"] else 0.0
        d0 = mean_distance(before, e["box_u"], e["box_v"], info)
        d1 = mean_distance(after, e["box_u"], e["box_v"], info)
        r_dist = 0.0 if np.isnan(d0) or np.isnan(d1) else max(d0 - d1, 0.0)
        r_box = rewards["box_reward"] * p["new_in_box"]
        r_push = 0.0 if p["new_on_floor"] > 0 else r_dist + r_box
        if change != p["change_pixels"] or r_change != p["reward_change"]:
            fail(f"probe {p['index']}/{p['probe']}: change {p['change_pixels']} / R^c {p['reward_change']}, recomputed {change} / {r_change}")
        for name, want in [("mean_dist", d0), ("next_mean_dist", d1)]:
            got = p[name]
            if not ((np.isnan(want) and (got is None or np.isnan(got))) or abs(got - want) <= 1e-4 * max(1.0, abs(want))):
                fail(f"probe {p['index']}/{p['probe']}: {name} {got}, recomputed {want}")
        for name, want in [("reward_dist", r_dist), ("reward_box", r_box), ("reward_push", r_push)]:
            if abs(p[name] - want) > 1e-4 * max(1.0, abs(want)):
                fail(f"probe {p['index']}/{p['probe']}: {name} {p[name]}, recomputed {want}")
    path = os.path.join(dataset, "probes.parquet")
    duck = duckdb.sql(f"select count(*), sum(reward_change) from '{path}'").fetchall()[0]
    print(json.dumps({"rows": len(probes), "duckdb_rows": duck[0], "leading_to_changes": int(duck[1])}))


if __name__ == "__main__":
    main()
