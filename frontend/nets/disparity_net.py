"""The sparse disparity network (Messikommer et al.): where a frame patch sits in the event
stream of the camera beside it, batched over all features of a frame.

Inputs per feature, in a canonical orientation where the disparity axis runs down the rows and
disparity grows with the row (see :func:`evvo.frontend.disparity_learned.disparity_inputs`):

- template (3, P, P): the rectified frame patch / 255 and two channels of normalised image
  coordinates (x, y in [-0.5, 0.5)); P is the preset's ``patch``: 63 in ``paper`` (the paper's
  template), 31 in ``cpu``;
- event strip (2B, 2P, P): SBT-Max of a fixed rectangle along the epipolar line covering
  disparities [d_min, d_min + P), squashed to PxP by a stride-2 convolution along the axis (the
  paper's rectangle is 122 x 63 for a 63x63 template).

Both go through FPN encoders (shared block with the tracker), the template's bottleneck is
correlated with the event map, a joint encoder reduces [template map, event map, correlation]
to a vector, frame attention mixes the features of the frame, and a linear head gives the
disparity offset from the strip's start in px. Deviations from the paper (documented): the
``cpu`` preset's 31x31 template (our ``demo`` sequences have a quarter of M3ED's resolution, so
31 px there cover more of the scene than the paper's 63 px on M3ED), no recurrence over a track's
frames (tried: docs/benchmarks.md).

``peak_prior`` (our addition, chosen at training time and stored in the checkpoint's config; the
committed ``cpu`` weights use it): the head predicts a residual to the soft-argmax of the
correlation along the disparity axis, so the output follows where the template matches instead
of regressing towards the disparities seen most in training (without it, held-out small
disparities came out 0.8 px too large; 10-15 px ones are still about 5 px too small with it;
docs/benchmarks.md).

``uncertainty`` (our addition, for the issue's "reject low-confidence disparities"): a small head
on the same fused vector predicts the scale ``b`` (px) of a Laplace distribution of the
disparity error, trained with its negative log-likelihood on the detached disparity (so the
disparity itself still learns from L1 alone; ``evvo train disparity`` with ``uncertainty``).
The pipeline weights each feature's depth with it and rejects the uncertain ones.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import torch
from torch import nn

from evvo.frontend.nets.blocks import FPNEncoder, FrameAttention, conv_bn

LOG_SCALE_MIN = -2.3  # the uncertainty head's smallest scale: b >= 0.1 px


@dataclass(frozen=True)
class DisparityWidths:
    encoder: tuple[int, int, int, int, int]
    feature_dim: int
    reduced: int
    joint: tuple[int, int, int]
    heads: int = 8
    patch: int = (
        31  # template side P, px; the event strip is 2P x P: disparities [d_min, d_min + P)
    )

    @property
    def strip(self) -> int:
        """Event rows along the epipolar axis."""
        return 2 * self.patch


class DisparityPreset(str, enum.Enum):
    paper = "paper"
    cpu = "cpu"


PRESETS = {
    DisparityPreset.paper: DisparityWidths(
        (32, 64, 128, 256, 384), 384, 128, (64, 128, 256), patch=63
    ),
    DisparityPreset.cpu: DisparityWidths((8, 16, 24, 32, 48), 24, 16, (16, 32, 64), heads=4),
}


class DisparityNet(nn.Module):
    def __init__(
        self,
        widths: DisparityWidths,
        num_bins: int = 5,
        peak_prior: bool = False,
        uncertainty: bool = False,
    ):
        super().__init__()
        self.widths = widths
        self.num_bins = num_bins
        self.peak_prior = peak_prior
        self.uncertainty = uncertainty
        self.patch = widths.patch
        d, w0 = widths.feature_dim, widths.encoder[0]
        self.template_encoder = FPNEncoder(3, widths.encoder, d)
        # stride 2 along the axis: (2B, 2P, P) -> (w0, P, P)
        self.squash = nn.Sequential(
            nn.Conv2d(2 * num_bins, w0, (2, 1), stride=(2, 1), bias=False),
            nn.BatchNorm2d(w0),
            nn.LeakyReLU(0.1),
        )
        self.event_encoder = FPNEncoder(w0, widths.encoder, d)
        self.key = nn.Linear(widths.encoder[-1], d)
        r = widths.reduced
        self.reduce_template = conv_bn(d, r, 1)
        self.reduce_events = conv_bn(d, r, 1)
        j0, j1, head = widths.joint
        self.joint = nn.Sequential(
            conv_bn(2 * r + 1, j0, 3, stride=2),  # 31 -> 15 (63 -> 31)
            conv_bn(j0, j1, 3, stride=2),  # 15 -> 7 (31 -> 15)
            conv_bn(j1, head, 3, stride=2),  # 7 -> 3 (15 -> 7)
            conv_bn(head, head, 3),  # 3 -> 1 (7 -> 5, max-pooled to 1 in predict)
        )
        self.attention = FrameAttention(head, widths.heads)
        self.out = nn.Linear(head, 1)
        nn.init.zeros_(self.out.weight)
        # start in the middle of the range (with the peak prior: at the soft-argmax)
        nn.init.constant_(self.out.bias, 0.0 if peak_prior else self.patch / 2)
        self.log_scale = None
        if uncertainty:  # log of the Laplace scale b, px; starts at b = 1 px
            self.log_scale = nn.Sequential(
                nn.BatchNorm1d(head), nn.Linear(head, 32), nn.ReLU(), nn.Linear(32, 1)
            )
            nn.init.zeros_(self.log_scale[-1].weight)
            nn.init.zeros_(self.log_scale[-1].bias)
        # squashed row r holds strip rows 2r, 2r + 1; a template-size window at disparity
        # offset d centres on strip row d + P // 2, so the row r matches d = 2r - (P // 2 - 0.5)
        self.register_buffer(
            "row_disparity",
            2.0 * torch.arange(self.patch) - (self.patch // 2 - 0.5),
            persistent=False,
        )

    @classmethod
    def from_preset(
        cls,
        preset: DisparityPreset | str,
        num_bins: int = 5,
        peak_prior: bool = False,
        uncertainty: bool = False,
    ) -> DisparityNet:
        return cls(PRESETS[DisparityPreset(preset)], num_bins, peak_prior, uncertainty)

    def forward(
        self, template: torch.Tensor, strip: torch.Tensor, groups: torch.Tensor | None = None
    ) -> torch.Tensor:
        """template (N, 3, P, P), strip (N, 2B, 2P, P), groups (N,) frame ids ->
        disparity offset from the strip's start (N,) px."""
        return self.predict(template, strip, groups)[0]

    def predict(
        self, template: torch.Tensor, strip: torch.Tensor, groups: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """As :meth:`forward`, with the Laplace scale of its error (N,) px (None without the
        ``uncertainty`` head)."""
        P = self.patch
        if template.shape[-2:] != (P, P) or strip.shape[-2:] != (2 * P, P):
            raise ValueError(
                f"this network takes {P}x{P} templates and {2 * P}x{P} strips, got "
                f"{tuple(template.shape[-2:])} and {tuple(strip.shape[-2:])}"
            )
        t_map, bottleneck = self.template_encoder(template)
        e_map, _ = self.event_encoder(self.squash(strip))
        key = self.key(bottleneck)
        n, d = key.shape
        logits = torch.einsum("nd,ndhw->nhw", key, e_map) / d**0.5
        corr = torch.softmax(logits.flatten(1), dim=1).view(n, 1, *logits.shape[1:])
        x = torch.cat([self.reduce_template(t_map), self.reduce_events(e_map), corr], dim=1)
        vector = self.joint(x).amax(dim=(-2, -1))  # 1x1 at P = 31: the identity
        fused = self.attention(vector, None, groups)
        out = self.out(fused)[:, 0]
        if self.peak_prior:  # soft-argmax along the disparity axis (rows of the map)
            out = out + corr[:, 0].sum(-1) @ self.row_disparity
        if self.log_scale is None:
            return out, None
        # the head reads a detached copy: it learns to judge the disparity, never to change it;
        # b is kept within [0.1, 150] px (a smaller one would make a near-hard depth factor)
        log_b = self.log_scale(fused.detach())[:, 0]
        return out, torch.exp(log_b.clamp(LOG_SCALE_MIN, 5.0))
