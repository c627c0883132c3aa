"""Load a pushbox model directory (`config.json` + `weights.safetensors`, written by `pushbox
train`) as a PyTorch module, build its input exactly as pushbox does, and choose the push its
`evaluate` policy would.

    import pushbox_torch
    model = pushbox_torch.load("runs/quick/models/mhead-visenc")
    x, p = pushbox_torch.encode_input(model.card, hm1, box_uv=(u, v), box_side=side, box_inner_width_m=w)
    out = model(x, p)                      # {"q", "mask", "score"}: [1, 16, res, res] each (mask may be None)
    k, row, col = pushbox_torch.choose_push(out["score"][0])
"""

import json
import math
import os

import numpy as np
import torch
from safetensors.torch import load_file
from torch import nn

from .network import ROTATIONS, PushNetwork

CARD_FORMAT = "pushbox-model"
CARD_FORMAT_VERSIONS = (2,)

__all__ = ["PushboxModel", "load", "encode_input", "view_maps", "choose_push", "ROTATIONS"]


class CardError(ValueError):
    """A model directory this loader cannot read, with the file and the reason."""


class PushboxModel(nn.Module):
    """The networks of one variant: SHead (Q), MHead (Q and mask from one network), TNets (a Q
    network and a mask network). `forward` returns Q, the mask probabilities and the score the
    policy maximizes (Q * mask with a mask, else Q)."""

    def __init__(self, card):
        super().__init__()
        self.card = card
        self.net = PushNetwork(card["network"])
        self.mask_net = PushNetwork(card["mask_network"]) if card.get("mask_network") else None

    def forward(self, heightmap, p_box):
        q, mask_logits = self.net(heightmap, p_box)
        if self.mask_net is not None:
            _, mask_logits = self.mask_net(heightmap, p_box)
        mask = torch.sigmoid(mask_logits) if mask_logits is not None else None
        score = q * mask if mask is not None else q
        return {"q": q, "mask": mask, "score": score}


def load(model_dir, map_location="cpu"):
    """The model of `model_dir` in inference mode. Refuses a card format it does not know and
    weights that do not match the card's networks, naming the file."""
    card_path = os.path.join(model_dir, "config.json")
    weights_path = os.path.join(model_dir, "weights.safetensors")
    try:
        with open(card_path) as f:
            card = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise CardError(f"{card_path}: not a readable pushbox model card ({e})") from e
    if card.get("format") != CARD_FORMAT or card.get("format_version") not in CARD_FORMAT_VERSIONS:
        raise CardError(
            f"{card_path}: format {card.get('format')!r} version {card.get('format_version')!r}; this loader "
            f"reads {CARD_FORMAT} versions {list(CARD_FORMAT_VERSIONS)} (upgrade pushbox_torch, or retrain)"
        )
    model = PushboxModel(card)
    tensors = load_file(weights_path, device=str(map_location))
    missing, unexpected = model.load_state_dict(tensors, strict=False)
    if missing or unexpected:
        raise CardError(
            f"{weights_path}: does not match the networks of {card_path} "
            f"({len(missing)} missing, e.g. {missing[:3]}; {len(unexpected)} unexpected, e.g. {unexpected[:3]})"
        )
    return model.eval()


def _box_footprint(world, side, p_box_m, inner_width_m):
    """The box's outer footprint [x0, x1, y0, y1] (walls included), as `BoxPlacement::footprint`."""
    normal = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)][side]
    along = (0.0, 1.0) if side in (0, 2) else (1.0, 0.0)
    offset = p_box_m[0] * along[0] + p_box_m[1] * along[1]
    t = world["box_wall_thickness_m"]
    o0 = world["table_side_m"] / 2.0
    w = inner_width_m / 2.0 + t
    out0, out1 = o0, o0 + 2.0 * t + world["box_inner_depth_m"]
    a0, a1 = offset - w, offset + w

    def point(outward, a):
        return (normal[0] * outward + along[0] * a, normal[1] * outward + along[1] * a)

    (xa, ya), (xb, yb) = point(out0, a0), point(out1, a1)
    return min(xa, xb), max(xa, xb), min(ya, yb), max(ya, yb)


def _centers_within(lo, hi, side_m, res):
    s = side_m / res
    half = side_m / 2.0
    first = max(math.ceil((lo + half) / s - 0.5), 0.0)
    last = min(math.floor((hi + half) / s - 0.5), res - 1.0)
    return (int(first), int(last)) if first <= last else None


def encode_input(card, hm1, box_uv, box_side, box_inner_width_m):
    """The network input of one state, as pushbox builds it: HM1 (or HM2 for VisEnc and Combined,
    the box's outer footprint painted at `world.hm2_box_height_m`) normalized as (h - offset) /
    scale, and p_box normalized by the resolution. `hm1`: [res, res] float32 metres (row 0 is y
    min); `box_uv`: p_box in pixels (u along columns); `box_side`: 0 +x, 1 +y, 2 -x, 3 -y.
    Returns ([1, 1, res, res], [1, 2]) float32 tensors."""
    world, train, network = card["world"], card["train"], card["network"]
    res = network["resolution"]
    hm = np.array(hm1, dtype=np.float32).reshape(res, res).copy()
    # pushbox keeps p_box and the width as float32 and does the geometry in float64.
    u, v = float(np.float32(box_uv[0])), float(np.float32(box_uv[1]))
    width = float(np.float32(box_inner_width_m))
    if network["encoding"] in ("visenc", "combined"):
        side_m = world["workspace_side_m"]
        s, half = side_m / res, side_m / 2.0
        p_box_m = (-half + (u + 0.5) * s, -half + (v + 0.5) * s)
        x0, x1, y0, y1 = _box_footprint(world, box_side, p_box_m, width)
        cols, rows = _centers_within(x0, x1, side_m, res), _centers_within(y0, y1, side_m, res)
        if cols is not None and rows is not None:
            hm[rows[0] : rows[1] + 1, cols[0] : cols[1] + 1] = np.float32(world["hm2_box_height_m"])
    offset = np.float32(train["heightmap_offset_m"])
    inverse = np.float32(1.0) / np.float32(train["heightmap_scale_m"])
    x = (hm - offset) * inverse
    p = np.array([[np.float32(u) / np.float32(res), np.float32(v) / np.float32(res)]], dtype=np.float32)
    return torch.from_numpy(x.reshape(1, 1, res, res)), torch.from_numpy(p)


def _symmetry(index):
    """Symmetry `index` in 0..8 of pushbox's order (`src/model/symmetry.rs`): (mirror, turns),
    the mirror x -> -x first, then counter-clockwise quarter turns."""
    return index >= 4, index % 4


def _view_of_action(mirror, turns, k, row, col, res):
    """Where push (k, row, col) goes under the symmetry; works on numpy arrays too."""
    if mirror:
        col = res - 1 - col
        k = (ROTATIONS + ROTATIONS // 2 - k) % ROTATIONS
    for _ in range(turns):
        row, col = col, res - 1 - row
    return (k + turns * ROTATIONS // 4) % ROTATIONS, row, col


def view_maps(model, hm1, box_uv, box_side, box_inner_width_m, views=1):
    """The maps `evaluate`'s policy reads with `evaluate.symmetry_views = views` (1, 2, 4 or 8):
    the network's q, mask and score [16, res, res] on each of the first `views` of the tabletop's
    symmetric views of the state, mapped back onto the state's own pushes and averaged in view
    order (one view: the network's own maps). Arguments as `encode_input`."""
    if views not in (1, 2, 4, 8):
        raise ValueError(f"views is {views}; expected 1, 2, 4 or 8")
    res = model.card["network"]["resolution"]
    last = np.float32(res - 1)
    hm = np.array(hm1, dtype=np.float32).reshape(res, res)
    inputs, boxes = [], []
    for index in range(views):
        mirror, turns = _symmetry(index)
        moved = hm[:, ::-1] if mirror else hm
        u, v = np.float32(box_uv[0]), np.float32(box_uv[1])
        side = box_side % 4
        if mirror:
            u, side = last - u, (6 - side) % 4
        for _ in range(turns):
            moved = np.rot90(moved, -1)
            u, v = last - v, u
        x, p = encode_input(model.card, np.ascontiguousarray(moved), (u, v), (side + turns) % 4, box_inner_width_m)
        inputs.append(x)
        boxes.append(p)
    with torch.no_grad():
        out = model(torch.cat(inputs), torch.cat(boxes))
    k, row, col = np.meshgrid(np.arange(ROTATIONS), np.arange(res), np.arange(res), indexing="ij")
    averaged = {}
    for name, maps in out.items():
        if maps is None:
            averaged[name] = None
            continue
        maps = maps.numpy()
        if views == 1:
            averaged[name] = torch.from_numpy(maps[0].copy())
            continue
        total = np.zeros((ROTATIONS, res, res), dtype=np.float32)
        for index in range(views):
            k2, row2, col2 = _view_of_action(*_symmetry(index), k, row, col, res)
            total = total + maps[index][k2, row2, col2]
        averaged[name] = torch.from_numpy(total * np.float32(1.0 / views))
    return averaged


def choose_push(score, banned=(), reach=(0, 0)):
    """The push `evaluate`'s policy takes from a score map [16, res, res]: the first maximum in
    (rotation, row, col) order, skipping NaN and the `banned` (rotation, row, col) pushes (those
    that changed nothing since the scene last changed) with, by `reach` = (pixels, rotation
    steps), every push whose start pixel is within that many pixels in row and in column at an
    orientation within that many steps around the circle (`evaluate.failed_push_reach_m` in
    pixels, floored, and `evaluate.failed_push_reach_rotations`). Should the bans cover every
    push, they are ignored, as pushbox does. Returns (rotation, row, col)."""
    flat = score.detach().reshape(-1).to(torch.float32).clone()
    res = score.shape[-1]
    plane = res * res
    flat[torch.isnan(flat)] = -math.inf
    if bool(torch.isinf(flat).all()) and bool((flat < 0).all()):
        raise ValueError("the score map holds no number")
    pixels, steps = reach
    steps = min(steps, ROTATIONS // 2)
    cube = flat.clone().reshape(ROTATIONS, res, res)
    for k, row, col in banned:
        for dk in range(-steps, steps + 1):
            kk = (k + dk) % ROTATIONS
            cube[kk, max(0, row - pixels) : row + pixels + 1, max(0, col - pixels) : col + pixels + 1] = -math.inf
    candidates = cube.reshape(-1)
    if bool(torch.isinf(candidates).all()) and bool((candidates < 0).all()):
        candidates = flat
    index = int(torch.argmax(candidates))  # the first maximum
    return index // plane, (index % plane) // res, index % res
