"""Exports a pushbox model directory to ONNX: inputs `heightmap` [B, 1, res, res] and `p_box`
[B, 2] (as `encode_input` builds them), outputs `q`, `mask` (for variants with a mask) and
`score`, each [B, 16, res, res].

usage: python -m pushbox_torch.export MODEL_DIR OUT.onnx
"""

import sys
import warnings

import torch

import pushbox_torch


class _Outputs(torch.nn.Module):
    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, heightmap, p_box):
        out = self.model(heightmap, p_box)
        if out["mask"] is None:
            return out["q"], out["score"]
        return out["q"], out["mask"], out["score"]


def export(model, path):
    """Writes `model` (from `pushbox_torch.load`) as ONNX to `path`."""
    res = model.card["network"]["resolution"]
    names = ["q", "score"] if model(torch.zeros(1, 1, res, res), torch.zeros(1, 2))["mask"] is None else ["q", "mask", "score"]
    # The TorchScript exporter needs nothing beyond torch (the newer one needs onnxscript).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        _export(model, path, res, names)


def _export(model, path, res, names):
    torch.onnx.export(
        _Outputs(model),
        (torch.zeros(1, 1, res, res), torch.zeros(1, 2)),
        path,
        input_names=["heightmap", "p_box"],
        output_names=names,
        dynamic_axes={name: {0: "batch"} for name in ["heightmap", "p_box", *names]},
        dynamo=False,
    )


def main(argv):
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    export(pushbox_torch.load(argv[0]), argv[1])
    print(f"wrote {argv[1]}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
