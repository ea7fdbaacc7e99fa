import copy

import pytest
import torch
from torch import nn

from evvo.frontend.nets.blocks import _fold_batch_norms, for_inference
from evvo.frontend.nets.disparity_net import DisparityNet
from evvo.frontend.nets.tracker_net import TrackerNet


def _randomised(net: nn.Module) -> nn.Module:
    """Batch-norm statistics and affine terms far from the identity, as after training, and
    the zero-initialised output layers given weights, so that every layer reaches the output."""
    g = torch.Generator().manual_seed(0)
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            c = m.num_features
            m.running_mean.copy_(torch.randn(c, generator=g))
            m.running_var.copy_(torch.rand(c, generator=g) + 0.5)
            m.weight.data.copy_(torch.randn(c, generator=g))
            m.bias.data.copy_(torch.randn(c, generator=g))
        elif isinstance(m, nn.Linear):
            m.weight.data.copy_(torch.randn(m.weight.shape, generator=g) / m.in_features**0.5)
    return net.eval()


def _conv_bn_blocks(net: nn.Module) -> list[nn.Sequential]:
    return [
        m
        for m in net.modules()
        if isinstance(m, nn.Sequential)
        and len(m) >= 2
        and isinstance(m[0], nn.Conv2d)
        and isinstance(m[1], nn.BatchNorm2d)
    ]


@pytest.mark.parametrize(
    "net",
    [
        TrackerNet.from_preset("cpu"),
        DisparityNet.from_preset("cpu", peak_prior=True, uncertainty=True),
    ],
    ids=["tracker", "disparity"],
)
def test_every_folded_block_computes_what_it_did(net):
    blocks = _conv_bn_blocks(_randomised(net))
    assert len(blocks) >= 10
    torch.manual_seed(0)
    for block in blocks:
        x = torch.randn(2, block[0].in_channels, 9, 9)
        with torch.no_grad():
            before = block(x)
            folded = copy.deepcopy(block)
            _fold_batch_norms(folded)
            after = folded(x)
        assert not any(isinstance(m, nn.BatchNorm2d) for m in folded)
        torch.testing.assert_close(after, before, atol=1e-5 * before.abs().max(), rtol=1e-5)


def test_folded_tracker_matches_the_eval_network():
    torch.manual_seed(0)
    net = _randomised(TrackerNet.from_preset("cpu"))
    folded = for_inference(copy.deepcopy(net))
    assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
    assert all(m.inplace for m in folded.modules() if isinstance(m, nn.LeakyReLU))
    template, events = torch.rand(5, 1, 31, 31), torch.rand(5, 10, 31, 31)
    with torch.no_grad():
        enc, enc_f = net.encode_template(template), folded.encode_template(template)
        out, state = net(enc, events)
        out_f, state_f = folded(enc_f, events)
        out2, state2 = net(enc, events, state)
        out2_f, state2_f = folded(enc_f, events, state_f)
    for a, b in [(enc_f[0], enc[0]), (enc_f[1], enc[1]), (out_f, out), (out2_f, out2)]:
        assert b.abs().max() > 1e-2  # not a comparison of two near-zero tensors
        torch.testing.assert_close(a, b, atol=1e-5 * b.abs().max(), rtol=1e-5)
    torch.testing.assert_close(state2_f.lstm[1], state2.lstm[1], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(state2_f.attention, state2.attention, atol=1e-5, rtol=1e-5)


def test_folded_disparity_network_matches_the_eval_network():
    torch.manual_seed(0)
    net = _randomised(DisparityNet.from_preset("cpu", peak_prior=True, uncertainty=True))
    folded = for_inference(copy.deepcopy(net))
    assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
    assert all(m.inplace for m in folded.modules() if isinstance(m, nn.LeakyReLU))
    fused = {}  # the vector both heads read, after every folded layer
    for name, m in (("eval", net), ("folded", folded)):
        m.attention.register_forward_hook(lambda _m, _i, out, name=name: fused.update({name: out}))
    template, strip = torch.rand(4, 3, 31, 31), torch.rand(4, 10, 62, 31)
    with torch.no_grad():
        d, scale = net.predict(template, strip)
        d_f, scale_f = folded.predict(template, strip)
    assert fused["eval"].abs().max() > 1e-2  # not a comparison of two near-zero tensors
    torch.testing.assert_close(d_f, d, atol=1e-5 * d.abs().max(), rtol=1e-5)
    torch.testing.assert_close(scale_f, scale, atol=1e-5 * scale.abs().max(), rtol=1e-5)
    torch.testing.assert_close(
        fused["folded"], fused["eval"], atol=1e-5 * fused["eval"].abs().max(), rtol=1e-5
    )
