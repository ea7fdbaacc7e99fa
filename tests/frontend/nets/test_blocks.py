import copy

import torch
from torch import nn

from evvo.frontend.nets.blocks import for_inference
from evvo.frontend.nets.disparity_net import DisparityNet
from evvo.frontend.nets.tracker_net import TrackerNet


def _random_batch_norms(net: nn.Module) -> nn.Module:
    """Batch-norm statistics and affine terms far from the identity, as after training."""
    g = torch.Generator().manual_seed(0)
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            c = m.num_features
            m.running_mean.copy_(torch.randn(c, generator=g))
            m.running_var.copy_(torch.rand(c, generator=g) + 0.5)
            m.weight.data.copy_(torch.randn(c, generator=g))
            m.bias.data.copy_(torch.randn(c, generator=g))
    return net.eval()


def test_folded_tracker_matches_the_eval_network():
    torch.manual_seed(0)
    net = _random_batch_norms(TrackerNet.from_preset("cpu"))
    folded = for_inference(copy.deepcopy(net))
    assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
    template, events = torch.rand(5, 1, 31, 31), torch.rand(5, 10, 31, 31)
    with torch.no_grad():
        out, state = net(net.encode_template(template), events)
        out_f, state_f = folded(folded.encode_template(template), events)
        out2, _ = net(net.encode_template(template), events, state)
        out2_f, _ = folded(folded.encode_template(template), events, state_f)
    assert out.abs().max() > 1e-3  # the comparison is not between two zeros
    torch.testing.assert_close(out_f, out, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out2_f, out2, atol=1e-4, rtol=1e-4)


def test_folded_disparity_network_matches_the_eval_network():
    torch.manual_seed(0)
    net = _random_batch_norms(DisparityNet.from_preset("cpu", peak_prior=True, uncertainty=True))
    folded = for_inference(copy.deepcopy(net))
    template, strip = torch.rand(4, 3, 31, 31), torch.rand(4, 10, 62, 31)
    with torch.no_grad():
        d, scale = net.predict(template, strip)
        d_f, scale_f = folded.predict(template, strip)
    torch.testing.assert_close(d_f, d, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(scale_f, scale, atol=1e-4, rtol=1e-4)
