"""Python baseline for `pushbox extract`: the same conversion with mcap + pyarrow (+ numpy).

Usage: extract_py.py EPISODES_DIR OUT.parquet

Decodes every episode log with the official mcap readers (protobuf decoding from the schemas in
the file), computes the paper's rewards with numpy exactly as pushbox does (1 mm change threshold,
tau_mask = 450 (0.002 / s)^2, d^M in 224-scale pixels, R^p), and writes one Parquet table with the
same columns (zstd). It exists to measure pushbox against; it is not part of the product.
"""

import glob
import os
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

SOURCES = ["random", "edge", "policy"]


def episode(path):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}["episode"]
        maps, pushes, outcomes = [], [], []
        for _, channel, _, msg in reader.iter_decoded_messages(topics=["/heightmap", "/push", "/outcome"]):
            if channel.topic == "/heightmap":
                maps.append(np.frombuffer(msg.data, dtype="<f4"))
            elif channel.topic == "/push":
                pushes.append(msg)
            else:
                outcomes.append(msg)
    return meta, maps, pushes, outcomes


def main():
    files = sorted(glob.glob(os.path.join(sys.argv[1], "*.mcap")))
    cols = {k: [] for k in [
        "episode_index", "step", "is_first", "is_last", "terminated", "truncated", "box_u", "box_v",
        "action_rot", "action_row", "action_col", "action_source", "change_pixels", "reward_change",
        "mean_dist", "next_mean_dist", "reward_dist", "new_in_box", "new_on_floor", "reward_box", "reward_push"]}
    hms, next_hms = [], []
    res = None
    for path in files:
        meta, maps, pushes, outcomes = episode(path)
        res = int(meta["heightmap_resolution"])
        s = 0.448 / res
        tau = 450.0 * (0.002 / s) ** 2
        centres = -0.224 + (np.arange(res) + 0.5) * s
        on_table = np.abs(centres) <= 0.168
        mask = np.outer(on_table, on_table)
        u, v = float(meta["box_u"]), float(meta["box_v"])
        rr, cc = np.meshgrid(np.arange(res), np.arange(res), indexing="ij")
        dist = np.sqrt((cc - u) ** 2 + (rr - v) ** 2).ravel() * (s / 0.002)
        mask = mask.ravel()

        def mean_dist(hm):
            obj = mask & (hm > np.float32(0.2) + np.float32(0.001))
            return np.float32(dist[obj].mean()) if obj.any() else np.float32(np.nan)

        n = len(pushes)
        for t, (push, outcome) in enumerate(zip(pushes, outcomes)):
            before, after = maps[t], maps[t + 1]
            change = int(np.count_nonzero(np.abs(before - after) >= np.float32(0.001)))
            d0, d1 = mean_dist(before), mean_dist(after)
            rd = 0.0 if (np.isnan(d0) or np.isnan(d1)) else max(0.0, float(d0 - d1))
            rb = 10.0 * outcome.new_in_box
            cols["episode_index"].append(int(meta["episode_index"]))
            cols["step"].append(t)
            cols["is_first"].append(t == 0)
            cols["is_last"].append(t == n - 1)
            cols["terminated"].append(outcome.on_table == 0)
            cols["truncated"].append(t == n - 1 and outcome.on_table != 0)
            cols["box_u"].append(u)
            cols["box_v"].append(v)
            cols["action_rot"].append(push.rotation)
            cols["action_row"].append(push.row)
            cols["action_col"].append(push.col)
            cols["action_source"].append(SOURCES[max(push.source - 1, 0)])
            cols["change_pixels"].append(change)
            cols["reward_change"].append(1.0 if change >= tau else 0.0)
            cols["mean_dist"].append(d0)
            cols["next_mean_dist"].append(d1)
            cols["reward_dist"].append(rd)
            cols["new_in_box"].append(outcome.new_in_box)
            cols["new_on_floor"].append(outcome.new_on_floor)
            cols["reward_box"].append(rb)
            cols["reward_push"].append(0.0 if outcome.new_on_floor > 0 else rd + rb)
            hms.append(before)
            next_hms.append(after)
    arrays = {k: pa.array(v) for k, v in cols.items()}
    for name, maps in (("heightmap", hms), ("next_heightmap", next_hms)):
        flat = pa.array(np.concatenate(maps), type=pa.float32())
        arrays[name] = pa.FixedSizeListArray.from_arrays(flat, res * res)
    pq.write_table(pa.table(arrays), sys.argv[2], compression="zstd")


if __name__ == "__main__":
    main()
