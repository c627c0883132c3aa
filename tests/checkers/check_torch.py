"""Checks the PyTorch loader (python/pushbox_torch) against pushbox's own rollouts: for every
state of every recorded rollout of a model's evaluation, the loader's input, network and policy
must give the Q and mask values `/push` logged at the chosen push, the score map `/policy/score`
logged for the chosen orientation, and the same chosen push (with the pushes that changed nothing
since the last change banned, as `evaluate.avoid_failed_repeats` does, with the reach and the
symmetric views of the rollout's `[evaluate]` settings). With --onnx, the same for
the ONNX export run by onnxruntime. Prints one JSON object; exits non-zero on any difference.

usage: check_torch.py [--onnx-dir DIR] MODEL_DIR EVAL_DIR [MODEL_DIR EVAL_DIR ...]
(one JSON line per model; with --onnx-dir each model is exported there and checked too)
"""

import glob
import json
import math
import os
import sys
import tomllib

import numpy as np
import torch
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

import pushbox_torch
import pushbox_torch.export

RELATIVE = 1e-4
ABSOLUTE = 1e-5


def fail(problem):
    print(problem, file=sys.stderr)
    sys.exit(1)


def close(a, b):
    return abs(a - b) <= ABSOLUTE + RELATIVE * max(abs(a), abs(b))


def read_rollout(path):
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        config = next(tomllib.loads(a.data.decode()) for a in reader.iter_attachments() if a.name == "config.toml")
        heightmaps, pushes, scores = [], [], []
        for _, channel, _, decoded in reader.iter_decoded_messages():
            if channel.topic == "/heightmap":
                heightmaps.append(np.frombuffer(decoded.data, dtype="<f4").reshape(decoded.height, decoded.width))
            elif channel.topic == "/push":
                pushes.append(decoded)
            elif channel.topic == "/policy/score":
                scores.append(np.frombuffer(decoded.data, dtype="<f4").reshape(decoded.height, decoded.width))
    return metadata["episode"], config, heightmaps, pushes, scores


def main():
    args = sys.argv[1:]
    onnx_dir = None
    if args[:1] == ["--onnx-dir"]:
        onnx_dir, args = args[1], args[2:]
    if not args or len(args) % 2:
        fail(__doc__)
    for number, (model_dir, eval_dir) in enumerate(zip(args[::2], args[1::2])):
        onnx_path = os.path.join(onnx_dir, f"model-{number}.onnx") if onnx_dir else None
        print(json.dumps(check(model_dir, eval_dir, onnx_path)))


def is_banned(push, banned, reach):
    """Whether `choose_push` with these bans and this reach skips `push`."""
    pixels, steps = reach
    for k, row, col in banned:
        turn = abs(push[0] - k) % pushbox_torch.ROTATIONS
        if min(turn, pushbox_torch.ROTATIONS - turn) <= steps and abs(push[1] - row) <= pixels and abs(push[2] - col) <= pixels:
            return True
    return False


def check(model_dir, eval_dir, onnx_path):
    model = pushbox_torch.load(model_dir)
    session = None
    if onnx_path is not None:
        import onnxruntime

        pushbox_torch.export.export(model, onnx_path)
        session = onnxruntime.InferenceSession(onnx_path, providers=["CPUExecutionProvider"])
    rollouts = sorted(glob.glob(os.path.join(eval_dir, "rollouts", "*.mcap")))
    if not rollouts:
        fail(f"{eval_dir}: no recorded rollouts")
    states, ties, worst_q, worst_score, worst_onnx = 0, 0, 0.0, 0.0, 0.0
    for path in rollouts:
        episode, config, heightmaps, pushes, scores = read_rollout(path)
        if len(scores) != len(pushes):
            fail(f"{path}: {len(pushes)} pushes but {len(scores)} score maps")
        res = int(episode["heightmap_resolution"])
        pixel = float(episode["workspace_side_m"]) / res
        rewards = config.get("rewards", {})
        threshold = np.float32(rewards.get("change_threshold_m", 0.001))
        tau = rewards.get("tau_mask_px_224", 450.0) * (0.002 / pixel) ** 2
        rules = config.get("evaluate", {})
        avoid = rules.get("avoid_failed_repeats", False)
        reach = (math.floor(rules.get("failed_push_reach_m", 0.0) / pixel + 1e-9), rules.get("failed_push_reach_rotations", 0))
        views = rules.get("symmetry_views", 1)
        banned = []
        for step, push in enumerate(pushes):
            x, p = pushbox_torch.encode_input(
                model.card,
                heightmaps[step],
                box_uv=(float(episode["box_u"]), float(episode["box_v"])),
                box_side=int(episode["box_side"]),
                box_inner_width_m=float(episode["box_inner_width_m"]),
            )
            with torch.no_grad():
                out = model(x, p)
            if views > 1:
                # The policy's maps are the views' means; the ONNX check below stays on the state's own.
                box = ((float(episode["box_u"]), float(episode["box_v"])), int(episode["box_side"]), float(episode["box_inner_width_m"]))
                averaged = pushbox_torch.view_maps(model, heightmaps[step], *box, views=views)
                out = dict(out, **{name: None if m is None else m.unsqueeze(0) for name, m in averaged.items()}, plain=out)
            logged = (push.rotation, push.row, push.col)
            chosen = pushbox_torch.choose_push(out["score"][0], banned if avoid else (), reach)
            if chosen != logged:
                # Averaged views sum in another rounding than pushbox's, and the views of a nearly
                # symmetric scene give nearly equal scores at symmetric pushes: a push that ties the
                # loader's maximum to float tolerance, and is not banned, is the same choice.
                tie = views > 1 and not is_banned(logged, banned if avoid else (), reach) and close(
                    float(out["score"][0][chosen]), float(out["score"][0][logged])
                )
                if not tie:
                    fail(f"{path} step {step}: the loader chooses {chosen}, pushbox pushed {logged}")
                ties += 1
            k, row, col = logged
            q = float(out["q"][0, k, row, col])
            if not close(q, push.q_value):
                fail(f"{path} step {step}: Q {q} against the logged {push.q_value}")
            worst_q = max(worst_q, abs(q - push.q_value) / max(abs(push.q_value), 1e-6))
            if out["mask"] is not None:
                m = float(out["mask"][0, k, row, col])
                if not close(m, push.mask_value):
                    fail(f"{path} step {step}: mask {m} against the logged {push.mask_value}")
            elif not math.isnan(push.mask_value):
                fail(f"{path} step {step}: no mask head but a logged mask value {push.mask_value}")
            ours = out["score"][0, k].numpy()
            scale = max(float(np.abs(scores[step]).max()), 1e-6)
            difference = float(np.abs(ours - scores[step]).max()) / scale
            if difference > RELATIVE:
                fail(f"{path} step {step}: the score map differs by {difference:.2e} of its largest value")
            worst_score = max(worst_score, difference)
            if session is not None:
                # A VisEnc network never reads p_box, so its graph has no such input.
                wanted = {i.name for i in session.get_inputs()}
                feed = {name: t.numpy() for name, t in (("heightmap", x), ("p_box", p)) if name in wanted}
                onnx_score = session.run(["score"], feed)[0]
                reference = out.get("plain", out)["score"].numpy()
                onnx_difference = float(np.abs(onnx_score - reference).max()) / max(float(np.abs(reference).max()), 1e-6)
                if onnx_difference > RELATIVE:
                    fail(f"{path} step {step}: the ONNX score differs from PyTorch's by {onnx_difference:.2e}")
                worst_onnx = max(worst_onnx, onnx_difference)
            changed = int((np.abs(heightmaps[step] - heightmaps[step + 1]) >= threshold).sum()) >= tau
            banned = [] if changed else banned + [logged]
            states += 1
    return {
        "model": model_dir,
        "variant": model.card["variant"],
        "encoding": model.card["network"]["encoding"],
        "rollouts": len(rollouts),
        "states": states,
        "views": views,
        "tied_choices": ties,
        "worst_q_relative": worst_q,
        "worst_score_relative": worst_score,
        "worst_onnx_relative": worst_onnx if session is not None else None,
    }


if __name__ == "__main__":
    main()
