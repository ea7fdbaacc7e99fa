"""Loading the committed networks: device and CPU threads come from the tracker config."""

import pytest
import torch

from evvo.config import EvvoConfig
from evvo.errors import ConfigError
from evvo.frontend.weights import inference_device, load_disparity_weights, load_tracker_weights


@pytest.fixture
def restore_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_num_threads_is_applied_when_the_tracker_loads(restore_threads):
    config = EvvoConfig().tracker
    config.num_threads = 1 if torch.get_num_threads() != 1 else 2
    net = load_tracker_weights(config)
    assert torch.get_num_threads() == config.num_threads
    assert next(net.parameters()).device == torch.device("cpu")


def test_disparity_weights_go_to_the_given_device():
    net = load_disparity_weights(EvvoConfig().disparity, torch.device("cpu"))
    assert {p.device.type for p in net.parameters()} == {"cpu"}


@pytest.mark.parametrize("device", ["not-a-device", "cuda:99", "mps"])
def test_an_unusable_device_is_a_config_error(device, restore_threads):
    if device == "mps" and torch.backends.mps.is_available():
        pytest.skip("this machine has MPS")
    config = EvvoConfig().tracker
    config.device = device
    with pytest.raises(ConfigError, match="tracker.device"):
        inference_device(config)
