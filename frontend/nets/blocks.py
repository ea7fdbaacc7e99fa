"""Building blocks shared by the tracker and disparity networks.

- :class:`FPNEncoder`: bottom-up convolutions to a 1x1 bottleneck vector, then a top-down path
  with lateral 1x1 convolutions and bilinear upsampling back to a per-pixel map.
- :class:`ConvLSTM`: a convolutional LSTM cell (state carried by the caller).
- :class:`RecurrentState`: the per-track state of a network with both (the tracker's).
- :class:`FrameAttention`: per-feature MLP of [feature, state], self-attention over the features
  of one frame (masked to the same sequence), LayerScale skip, gated state update.

Conv + BatchNorm + LeakyReLU(0.1) everywhere, as in the paper.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


def conv_bn(c_in: int, c_out: int, k: int, stride: int = 1, padding: int = 0) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, k, stride=stride, padding=padding, bias=False),
        nn.BatchNorm2d(c_out),
        nn.LeakyReLU(0.1),
    )


class FPNEncoder(nn.Module):
    """(B, C, H, W) -> per-pixel map (B, D, H, W) and bottleneck vector (B, W4).

    Bottom-up for a 31x31 patch: 1x1 (31) -> two 5x5 (23) -> two 5x5 (15) -> 3x3 stride 2 +
    3x3 (5) -> 5x5 (1). Larger inputs leave a larger top level, max-pooled to the bottleneck
    vector (the identity at 31x31). Top-down: lateral 1x1 to ``out_channels``, bilinear
    upsampling, 3x3 smoothing.
    """

    def __init__(self, in_channels: int, widths: tuple[int, ...], out_channels: int):
        super().__init__()
        w0, w1, w2, w3, w4 = widths
        self.stage0 = conv_bn(in_channels, w0, 1)
        self.stage1 = nn.Sequential(conv_bn(w0, w1, 5), conv_bn(w1, w1, 5))
        self.stage2 = nn.Sequential(conv_bn(w1, w2, 5), conv_bn(w2, w2, 5))
        self.stage3 = nn.Sequential(conv_bn(w2, w3, 3, stride=2), conv_bn(w3, w3, 3))
        self.stage4 = conv_bn(w3, w4, 5)
        self.lateral = nn.ModuleList([nn.Conv2d(w, out_channels, 1) for w in (w0, w1, w2, w3, w4)])
        self.smooth = nn.ModuleList(
            [conv_bn(out_channels, out_channels, 3, padding=1) for _ in range(4)]
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c0 = self.stage0(x)
        c1 = self.stage1(c0)
        c2 = self.stage2(c1)
        c3 = self.stage3(c2)
        c4 = self.stage4(c3)
        top = self.lateral[4](c4)
        for level, lower in zip((3, 2, 1, 0), (c3, c2, c1, c0), strict=True):
            top = F.interpolate(top, size=lower.shape[-2:], mode="bilinear", align_corners=False)
            top = self.smooth[level](top + self.lateral[level](lower))
        return top, c4.amax(dim=(-2, -1))


class ConvLSTM(nn.Module):
    """Convolutional LSTM cell: ``(x, (h, c)) -> (h', c')``, all (B, C, H, W)."""

    def __init__(self, in_channels: int, hidden: int, kernel: int = 3):
        super().__init__()
        self.hidden = hidden
        self.gates = nn.Conv2d(in_channels + hidden, 4 * hidden, kernel, padding=kernel // 2)

    def forward(
        self, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if state is None:
            zeros = x.new_zeros(x.shape[0], self.hidden, *x.shape[-2:])
            state = (zeros, zeros)
        h, c = state
        i, f, o, g = self.gates(torch.cat([x, h], dim=1)).chunk(4, dim=1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        return h, c


@dataclass
class RecurrentState:
    """Recurrent state of N tracks: ConvLSTM (h, c) and frame-attention state S."""

    lstm: tuple[torch.Tensor, torch.Tensor] | None = None
    attention: torch.Tensor | None = None

    def select(self, keep: torch.Tensor) -> RecurrentState:
        """The state of the tracks at ``keep`` ((N,) bool, or indices)."""
        lstm = None if self.lstm is None else (self.lstm[0][keep], self.lstm[1][keep])
        attention = None if self.attention is None else self.attention[keep]
        return RecurrentState(lstm, attention)

    def float(self) -> RecurrentState:
        """The same state in float32 (a forward under bfloat16 autocast returns bfloat16 parts;
        the state carried between steps keeps float32's precision)."""
        lstm = None if self.lstm is None else (self.lstm[0].float(), self.lstm[1].float())
        attention = None if self.attention is None else self.attention.float()
        return RecurrentState(lstm, attention)


class FrameAttention(nn.Module):
    """Shares information across the features of one frame (paper, Eq. frame attention).

    ``forward(x, state, groups)``: x (N, D) feature vectors, state (N, D) or None, groups (N,)
    sequence ids (attention only within a group). Returns the new state (N, D).
    """

    def __init__(self, dim: int, heads: int = 8, layerscale_init: float = 1e-5):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(2 * dim, dim), nn.LeakyReLU(0.1), nn.Linear(dim, dim), nn.LeakyReLU(0.1)
        )
        self.attention = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.layerscale = nn.Parameter(torch.full((dim,), layerscale_init))
        self.gate = nn.Linear(2 * dim, dim)

    def forward(
        self, x: torch.Tensor, state: torch.Tensor | None, groups: torch.Tensor | None = None
    ) -> torch.Tensor:
        if state is None:
            state = torch.zeros_like(x)
        z = self.mlp(torch.cat([x, state], dim=1))
        mask = None
        if groups is not None:
            mask = groups[:, None] != groups[None, :]  # True = not allowed to attend
        attended, _ = self.attention(z[None], z[None], z[None], attn_mask=mask, need_weights=False)
        fused = z + self.layerscale * attended[0]
        g = torch.sigmoid(self.gate(torch.cat([state, fused], dim=1)))
        return g * state + (1 - g) * fused


def for_inference(net: nn.Module) -> nn.Module:
    """Eval mode, each convolution's batch norm folded into its weights and bias (64
    features on this CPU: tracker step 8.7 % and disparity forward 10.8 % faster, outputs
    equal to about 6e-6 px with the committed weights), the activations in place (each
    LeakyReLU overwrites the fresh output of the layer before it: no allocation, the same
    outputs), and the weights in channels-last layout: oneDNN's convolutions on 31x31 patches
    run about 25 % faster on this CPU in that layout (``evvo bench --only latency``). Inputs
    may stay contiguous. For inference only: the folded network no longer trains like the
    original."""
    net = net.eval()
    for module in net.modules():
        if isinstance(module, nn.Sequential):
            _fold_batch_norms(module)
        if isinstance(module, nn.LeakyReLU):
            module.inplace = True
    return net.to(memory_format=torch.channels_last)


def _fold_batch_norms(block: nn.Sequential) -> None:
    """Replace each (Conv2d, BatchNorm2d) pair of ``block`` by the equivalent Conv2d and an
    Identity, in place (names and indices stay, so state-dict keys of the convolutions do)."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    for i in range(len(block) - 1):
        conv, bn = block[i], block[i + 1]
        if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
            block[i] = fuse_conv_bn_eval(conv, bn)
            block[i + 1] = nn.Identity()
