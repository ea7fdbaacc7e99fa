"""The data-driven feature tracker network (Messikommer et al.), batched over all features.

Per feature: a template patch (1 channel, frame / 255) encoded once per track, an SBT-Max event
patch (10 channels) encoded every step; the template's bottleneck vector is correlated with every
pixel of the event feature map (softmax over positions); correlation and both maps (reduced)
feed a joint encoder with a ConvLSTM; the frame attention module fuses all features of the frame
and a linear layer gives the displacement (N, 2) px for this step.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import torch
from torch import nn

from evvo.frontend.nets.blocks import (
    ConvLSTM,
    FPNEncoder,
    FrameAttention,
    RecurrentState,
    conv_bn,
)

PATCH = 31


@dataclass(frozen=True)
class TrackerWidths:
    encoder: tuple[int, int, int, int, int]
    feature_dim: int  # FPN output channels (per-pixel maps, correlation)
    reduced: int  # each map reduced to this many channels for the joint encoder
    joint: tuple[int, int, int, int]  # two convs, ConvLSTM hidden, head
    heads: int = 8


class TrackerPreset(str, enum.Enum):
    paper = "paper"
    cpu = "cpu"


PRESETS = {
    TrackerPreset.paper: TrackerWidths((32, 64, 128, 256, 384), 384, 128, (64, 128, 128, 256)),
    TrackerPreset.cpu: TrackerWidths((8, 16, 24, 32, 48), 24, 16, (16, 32, 32, 64), heads=4),
}


TrackerState = RecurrentState  # the tracker's name for the shared state


class TrackerNet(nn.Module):
    def __init__(self, widths: TrackerWidths, num_bins: int = 5):
        super().__init__()
        self.widths = widths
        d = widths.feature_dim
        self.template_encoder = FPNEncoder(1, widths.encoder, d)
        self.event_encoder = FPNEncoder(2 * num_bins, widths.encoder, d)
        self.key = nn.Linear(widths.encoder[-1], d)  # bottleneck -> correlation key
        r = widths.reduced
        self.reduce_template = conv_bn(d, r, 1)
        self.reduce_events = conv_bn(d, r, 1)
        j0, j1, hidden, head = widths.joint
        self.joint_in = nn.Sequential(
            conv_bn(2 * r + 1, j0, 3, stride=2, padding=0),  # 31 -> 15
            conv_bn(j0, j1, 3, stride=2, padding=0),  # 15 -> 7
        )
        self.lstm = ConvLSTM(j1, hidden)
        self.joint_out = nn.Sequential(
            conv_bn(hidden, head, 3, stride=2, padding=0),  # 7 -> 3
            conv_bn(head, head, 3),  # 3 -> 1
        )
        self.attention = FrameAttention(head, widths.heads)
        self.displacement = nn.Linear(head, 2)

    @classmethod
    def from_preset(cls, preset: TrackerPreset | str, num_bins: int = 5) -> TrackerNet:
        return cls(PRESETS[TrackerPreset(preset)], num_bins)

    def encode_template(self, template: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, 1, 31, 31) in [0, 1] -> (reduced map (N, R, 31, 31), key (N, D)); once per
        track."""
        feature_map, bottleneck = self.template_encoder(template)
        return self.reduce_template(feature_map), self.key(bottleneck)

    def forward(
        self,
        template: tuple[torch.Tensor, torch.Tensor],
        events: torch.Tensor,
        state: TrackerState | None = None,
        groups: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, TrackerState]:
        """One step for N features: events (N, 2B, 31, 31) -> displacement (N, 2) px, state."""
        state = state or TrackerState()
        template_map, key = template
        event_map, _ = self.event_encoder(events)
        n, d = key.shape
        logits = torch.einsum("nd,ndhw->nhw", key, event_map) / d**0.5
        correlation = torch.softmax(logits.flatten(1), dim=1).view(n, 1, PATCH, PATCH)
        reduced = self.reduce_events(event_map)
        joint = self.joint_in(torch.cat([template_map, reduced, correlation], dim=1))
        h, c = self.lstm(joint, state.lstm)
        vector = self.joint_out(h).flatten(1)
        attention = self.attention(vector, state.attention, groups)
        return self.displacement(attention), TrackerState((h, c), attention)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
