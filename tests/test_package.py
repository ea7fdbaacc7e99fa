"""Packaging: the top-level folders install as evvo subpackages, never as generic names."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parent.parent


def test_folders_map_to_evvo_subpackages():
    import evvo.backend
    import evvo.frontend
    import evvo.tools

    assert Path(evvo.frontend.__file__).parent == ROOT / "frontend"
    assert Path(evvo.backend.__file__).parent == ROOT / "backend"
    assert Path(evvo.tools.__file__).parent == ROOT / "tools"


def test_every_package_folder_is_listed_in_pyproject():
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(conf["packages"])
    dirs = conf["package-dir"]
    found = set()
    for name, folder in dirs.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            found.add(".".join([name, *rel.parts]))
    assert found <= listed, f"missing from pyproject packages: {sorted(found - listed)}"


def test_generic_names_are_not_installed(tmp_path):
    """From a folder outside the repository, only ``evvo`` is importable, not ``tools`` etc."""
    code = (
        "import importlib.util, json; "
        "print(json.dumps({n: importlib.util.find_spec(n) is not None "
        "for n in ('evvo', 'evvo.tools', 'tools', 'frontend', 'backend')}))"
    )
    done = subprocess.run(
        [sys.executable, "-c", code],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
        env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
    )
    found = json.loads(done.stdout)
    assert found == {
        "evvo": True,
        "evvo.tools": True,
        "tools": False,
        "frontend": False,
        "backend": False,
    }


def test_openmp_threads_wait_passively_unless_the_user_chose():
    """Importing evvo makes torch's OpenMP threads sleep instead of spin while they wait (two
    runs at once each ran 5.4x slower with spinning threads); a user's own setting stays."""
    code = "import os, evvo; print(os.environ['OMP_WAIT_POLICY'])"
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.strip() == "PASSIVE"
    env["OMP_WAIT_POLICY"] = "ACTIVE"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.stdout.strip() == "ACTIVE"


def test_torch_openmp_threads_spin_no_more_when_evvo_comes_first():
    """The setting reaches torch's OpenMP runtime (GNU libgomp: a spin count of 0)."""
    code = "import evvo, torch; torch.set_num_threads(2); torch.ones(4).sum()"
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    env["OMP_DISPLAY_ENV"] = "VERBOSE"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    if "GOMP_SPINCOUNT" not in out.stderr + out.stdout:
        pytest.skip("torch's OpenMP runtime is not GNU libgomp")
    assert "OMP_WAIT_POLICY = 'PASSIVE'" in out.stderr + out.stdout
    assert "GOMP_SPINCOUNT = '0'" in out.stderr + out.stdout
