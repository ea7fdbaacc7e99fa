import torch

from evvo.frontend.nets.blocks import FrameAttention
from evvo.frontend.nets.tracker_net import TrackerNet, count_parameters


def test_shapes_state_and_parameter_counts():
    torch.manual_seed(0)
    net = TrackerNet.from_preset("cpu").eval()
    with torch.no_grad():
        template = net.encode_template(torch.rand(5, 1, 31, 31))
        d1, s1 = net(template, torch.rand(5, 10, 31, 31))
        d2, s2 = net(template, torch.rand(5, 10, 31, 31), s1)
    assert d1.shape == d2.shape == (5, 2)
    assert s2.lstm[0].shape[0] == 5 and s2.attention.shape[0] == 5
    keep = torch.tensor([True, False, True, True, False])
    assert s2.select(keep).lstm[0].shape[0] == 3
    assert count_parameters(net) < 1_000_000  # cpu preset: trainable on 2 cores
    assert count_parameters(TrackerNet.from_preset("paper")) > 20_000_000


def test_frame_attention_is_masked_by_sequence():
    torch.manual_seed(0)
    att = FrameAttention(16, heads=4, layerscale_init=1.0).eval()
    x = torch.rand(6, 16)
    groups = torch.tensor([0, 0, 0, 1, 1, 1])
    with torch.no_grad():
        out = att(x, None, groups)
        x2 = x.clone()
        x2[3:] = torch.rand(3, 16)  # change group 1 only
        out2 = att(x2, None, groups)
    torch.testing.assert_close(out[:3], out2[:3])
    assert not torch.allclose(out[3:], out2[3:])


def test_a_few_training_steps_lower_the_loss():
    torch.manual_seed(0)
    net = TrackerNet.from_preset("cpu")
    template = torch.rand(8, 1, 31, 31)
    events = torch.rand(8, 10, 31, 31)
    target = torch.randn(8, 2)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        pred, _ = net(net.encode_template(template), events)
        loss = (pred - target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]
