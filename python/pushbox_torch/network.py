"""The push network of a pushbox model card in PyTorch, module for module the twin of
`src/model/network.rs`. Parameter names are burn's module paths (`net.encoder.2.blocks.1.reduce.weight`,
`net.decoder.0...`), so `weights.safetensors` loads strictly without renaming: the layout is
pushbox's, including the decoder order (`decoder.0` runs at the coarsest level) and burn's
parameter names (batch norms' `gamma`, `beta`; linear weights stored [in, out])."""

import torch
import torch.nn.functional as F
from torch import nn

LEVELS = 4
TARGET_CHANNELS = 8
ROTATIONS = 16
BATCH_NORM_EPSILON = 1e-5  # burn's BatchNormConfig default


class Conv(nn.Module):
    """Stride-1 convolution with padding kernel // 2 (burn's `weight` [out, in, k, k] and `bias`)."""

    def __init__(self, cin, cout, k):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(cout, cin, k, k))
        self.bias = nn.Parameter(torch.zeros(cout))
        self.padding = k // 2

    def forward(self, x):
        return F.conv2d(x, self.weight, self.bias, padding=self.padding)


class BatchNorm(nn.Module):
    """Inference-mode batch norm with burn's parameter names."""

    def __init__(self, c):
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(c))
        self.beta = nn.Parameter(torch.zeros(c))
        self.register_buffer("running_mean", torch.zeros(c))
        self.register_buffer("running_var", torch.ones(c))

    def forward(self, x):
        return F.batch_norm(x, self.running_mean, self.running_var, self.gamma, self.beta, False, 0.0, BATCH_NORM_EPSILON)


class Linear(nn.Module):
    """burn's linear layer: `weight` [in, out]."""

    def __init__(self, cin, cout):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(cin, cout))
        self.bias = nn.Parameter(torch.zeros(cout))

    def forward(self, x):
        return x @ self.weight + self.bias


class Residual(nn.Module):
    """1x1 to half the input width, 3x3, 1x1, a 1x1 shortcut when the width changes; ReLU(BN(sum))."""

    def __init__(self, cin, cout):
        super().__init__()
        mid = max(cin // 2, 1)
        self.reduce, self.reduce_bn = Conv(cin, mid, 1), BatchNorm(mid)
        self.spatial, self.spatial_bn = Conv(mid, mid, 3), BatchNorm(mid)
        self.expand, self.expand_bn = Conv(mid, cout, 1), BatchNorm(cout)
        self.shortcut = Conv(cin, cout, 1) if cin != cout else None
        self.out_bn = BatchNorm(cout)

    def forward(self, x):
        body = F.relu(self.reduce_bn(self.reduce(x)))
        body = F.relu(self.spatial_bn(self.spatial(body)))
        body = self.expand_bn(self.expand(body))
        shortcut = self.shortcut(x) if self.shortcut is not None else x
        return F.relu(self.out_bn(body + shortcut))


class Stack(nn.Module):
    def __init__(self, widths):
        super().__init__()
        self.blocks = nn.ModuleList(Residual(cin, cout) for cin, cout in widths)

    def forward(self, x):
        for block in self.blocks:
            x = block(x)
        return x


def stack(cin, cout, count):
    return Stack([(cin if i == 0 else cout, cout) for i in range(count)])


def widening_last(cin, cout, count):
    return Stack([(cin, cout if i + 1 == count else cin) for i in range(count)])


class Head(nn.Module):
    """k x k conv C -> 16, BN, ReLU, k x k conv 16 -> 16: one channel per push orientation."""

    def __init__(self, c, k):
        super().__init__()
        self.first, self.first_bn, self.second = Conv(c, ROTATIONS, k), BatchNorm(ROTATIONS), Conv(ROTATIONS, ROTATIONS, k)

    def forward(self, x):
        return self.second(F.relu(self.first_bn(self.first(x))))


class TargetBranch(nn.Module):
    """BotEnc: p_box -> FC -> (res/16)^2 x 2 -> 3x3 conv -> 8 channels."""

    def __init__(self, side):
        super().__init__()
        self.side = side
        self.fc = Linear(2, side * side * 2)
        self.conv = Conv(2, TARGET_CHANNELS, 3)

    def forward(self, p_box):
        x = F.relu(self.fc(p_box)).reshape(p_box.shape[0], 2, self.side, self.side)
        return F.relu(self.conv(x))


def upsample(x):
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)


class PushNetwork(nn.Module):
    """One network of a card's `network` / `mask_network` entry."""

    def __init__(self, config):
        super().__init__()
        f, c = config["front_channels"], config["channels"]
        branch = config["encoding"] in ("botenc", "combined")
        extra = TARGET_CHANNELS if branch else 0
        self.front_conv, self.front_bn = Conv(1, f, 7), BatchNorm(f)
        self.front = widening_last(f, c, 3)
        self.encoder = nn.ModuleList(stack(c, c, 3) for _ in range(LEVELS))
        self.skips = nn.ModuleList(stack(c, c, 2) for _ in range(LEVELS))
        self.bottleneck = stack(c + extra, c, 3)
        self.decoder = nn.ModuleList(Residual(c + extra, c) for _ in range(LEVELS))
        self.target = TargetBranch(config["resolution"] >> LEVELS) if branch else None
        self.q_head = Head(c, config["head_kernel"]) if config["q_head"] else None
        self.mask_head = Head(c, config["head_kernel"]) if config["mask_head"] else None

    def forward(self, heightmap, p_box):
        """heightmap [B, 1, res, res] (normalized), p_box [B, 2] (normalized) -> (Q, mask logits),
        each [B, 16, res, res] or None."""
        x = self.front(F.relu(self.front_bn(self.front_conv(heightmap))))
        skips = []
        for level in range(LEVELS):
            x = self.encoder[level](x)
            skips.append(self.skips[level](x))
            x = F.max_pool2d(x, 2, 2)
        target = self.target(p_box) if self.target is not None else None
        if target is not None:
            x = torch.cat([x, target], 1)
        x = self.bottleneck(x)
        for level in reversed(range(LEVELS)):
            x = upsample(x) + skips[level]
            if target is not None:
                target = upsample(target)
                x = torch.cat([x, target], 1)
            # pushbox's decoder.0 runs at the coarsest level.
            x = self.decoder[LEVELS - 1 - level](x)
        q = self.q_head(x) if self.q_head is not None else None
        mask_logits = self.mask_head(x) if self.mask_head is not None else None
        return q, mask_logits
