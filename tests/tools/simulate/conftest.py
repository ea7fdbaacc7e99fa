from pathlib import Path

import pytest

from evvo.tools.simulate.config import build_config
from evvo.tools.simulate.run import simulate


@pytest.fixture(scope="session")
def tiny_clean(tmp_path_factory) -> tuple:
    """A clean (ideal sensor) tiny sequence: (config, result, data root)."""
    root = tmp_path_factory.mktemp("sim")
    cfg = build_config("tiny", name="tiny_clean", seed=2, clean=True)
    return cfg, simulate(cfg, root), Path(root)


@pytest.fixture(scope="session")
def tiny_noisy(tmp_path_factory) -> tuple:
    root = tmp_path_factory.mktemp("sim")
    cfg = build_config("tiny", name="tiny_noisy", seed=11)
    return cfg, simulate(cfg, root), Path(root)
