"""External check of pushbox MCAP episode logs with the official readers.

For each file: the `mcap` reader (CRCs validated) decodes every message through the schemas stored
in the file; every foxglove.* message is parsed again with the official foxglove-schemas-protobuf
classes; per-channel counts must match the summary statistics; the episode's own bookkeeping
(pushes, heightmaps, metadata) must agree. Then `rerun mcap check` must pass and Rerun's
McapReader must see an Image on /heightmap, a Transform3D on /tf, a TextLog on /log and decoded
fields for /push and /outcome (and /probe where the log has probes). Prints one JSON object per
file; exits non-zero on any problem.
"""

import json
import os
import subprocess
import sys
from collections import Counter

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

FOXGLOVE = {
    "foxglove.RawImage": RawImage,
    "foxglove.FrameTransforms": FrameTransforms,
    "foxglove.SceneUpdate": SceneUpdate,
    "foxglove.Log": Log,
}


def fail(path, problem):
    print(f"{path}: {problem}", file=sys.stderr)
    sys.exit(1)


def check_with_mcap(path):
    counts = Counter()
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        if summary is None or summary.statistics is None:
            fail(path, "no summary statistics")
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = [a.name for a in reader.iter_attachments()]
        heightmaps = []
        pushes = []
        outcomes = []
        probes = []
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] += 1
            official = FOXGLOVE.get(schema.name)
            if official is not None:
                parsed = official()
                parsed.ParseFromString(message.data)
            else:
                parsed = decoded
            if channel.topic == "/heightmap":
                if parsed.encoding != "32FC1" or parsed.step != parsed.width * 4:
                    fail(path, f"/heightmap has encoding {parsed.encoding} step {parsed.step}")
                if len(parsed.data) != parsed.width * parsed.height * 4:
                    fail(path, "/heightmap data length does not match width x height x 4")
                heightmaps.append(parsed)
            elif channel.topic == "/heightmap/preview" and parsed.encoding != "rgb8":
                fail(path, f"/heightmap/preview has encoding {parsed.encoding}")
            elif channel.topic == "/policy/score":
                if parsed.encoding != "32FC1" or len(parsed.data) != parsed.width * parsed.height * 4:
                    fail(path, f"/policy/score has encoding {parsed.encoding} and {len(parsed.data)} bytes")
            elif channel.topic == "/policy/score/preview" and parsed.encoding != "rgb8":
                fail(path, f"/policy/score/preview has encoding {parsed.encoding}")
            elif channel.topic == "/push":
                pushes.append(parsed)
            elif channel.topic == "/outcome":
                outcomes.append(parsed)
            elif channel.topic == "/probe":
                probes.append(parsed)
            if message.log_time != message.publish_time:
                fail(path, f"{channel.topic}: log_time != publish_time")
    stats = summary.statistics
    by_id = {cid: summary.channels[cid].topic for cid in summary.channels}
    expected = {by_id[cid]: n for cid, n in stats.channel_message_counts.items()}
    if dict(counts) != expected:
        fail(path, f"decoded counts {dict(counts)} differ from the statistics {expected}")
    if sum(counts.values()) != stats.message_count:
        fail(path, "message_count differs from the messages read")
    episode = metadata.get("episode")
    if episode is None:
        fail(path, "no `episode` metadata record")
    n_pushes = int(episode["pushes"])
    if len(pushes) != n_pushes or len(outcomes) != n_pushes or len(heightmaps) != n_pushes + 1:
        fail(path, f"{n_pushes} pushes in the metadata but {len(pushes)} /push, {len(outcomes)} /outcome, {len(heightmaps)} /heightmap")
    for i, (push, outcome) in enumerate(zip(pushes, outcomes)):
        if push.step != i or outcome.step != i:
            fail(path, f"push {i} is numbered {push.step} / {outcome.step}")
        if not (0 <= push.rotation < 16):
            fail(path, f"push {i} has rotation {push.rotation}")
    res = int(episode["heightmap_resolution"])
    if heightmaps[0].width != res or heightmaps[0].height != res:
        fail(path, "heightmap size differs from the metadata's resolution")
    in_box = sum(o.new_in_box for o in outcomes)
    if in_box != int(episode["n_in_box"]):
        fail(path, "the outcomes' new_in_box do not add up to n_in_box")
    if "config.toml" not in attachments:
        fail(path, "no config.toml attachment")
    if len(probes) != int(episode.get("probes", "0")):
        fail(path, f"{len(probes)} /probe messages but the metadata says {episode.get('probes', '0')}")
    for probe in probes:
        if not (0 <= probe.step < n_pushes) or probe.push.step != probe.step or probe.outcome.step != probe.step:
            fail(path, f"probe {probe.probe} of state {probe.step} is numbered {probe.push.step} / {probe.outcome.step}")
        if probe.resolution != res or len(probe.heightmap) != res * res * 4:
            fail(path, f"probe {probe.probe} of state {probe.step}: {len(probe.heightmap)} heightmap bytes at {probe.resolution} px")
    return {
        "counts": dict(counts),
        "pushes": n_pushes,
        "resolution": res,
        "policy": episode.get("policy"),
        "probes": len(probes),
        # NaN (no value) is reported as null.
        "q_values": [p.q_value if p.q_value == p.q_value else None for p in pushes],
        "mask_values": [p.mask_value if p.mask_value == p.mask_value else None for p in pushes],
    }


def check_with_rerun(path, counts):
    rerun = os.path.join(os.path.dirname(sys.executable), "rerun")
    done = subprocess.run([rerun, "mcap", "check", path], capture_output=True, text=True)
    if done.returncode != 0:
        fail(path, f"`rerun mcap check` failed:\n{done.stdout}\n{done.stderr}")
    import rerun.chunk as chunk

    columns = {}
    rows = Counter()
    for c in chunk.McapReader(path).stream():
        names = [f.name for f in c.to_record_batch().schema]
        if "message_log_time" not in names:
            continue
        columns.setdefault(str(c.entity_path), set()).update(names)
        rows[str(c.entity_path)] += c.num_rows
    wanted = {
        "/heightmap": "Image:buffer",
        "/tf": "Transform3D:translation",
        "/log": "TextLog:text",
        "/push": "pushbox.Push:message",
        "/outcome": "pushbox.PushOutcome:message",
    }
    if counts.get("/probe"):
        wanted["/probe"] = "pushbox.Probe:message"
    for entity, column in wanted.items():
        if column not in columns.get(entity, set()):
            fail(path, f"Rerun shows no {column} for {entity} (columns: {sorted(columns.get(entity, []))})")
    if rows["/heightmap"] != counts["/heightmap"]:
        fail(path, f"Rerun read {rows['/heightmap']} heightmaps, mcap {counts['/heightmap']}")
    return {entity: rows[entity] for entity in wanted}


def main():
    results = {}
    for path in sys.argv[1:]:
        report = check_with_mcap(path)
        report["rerun_rows"] = check_with_rerun(path, report["counts"])
        results[path] = report
    print(json.dumps(results, indent=1, sort_keys=True))


if __name__ == "__main__":
    main()
