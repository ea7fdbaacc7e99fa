import subprocess
import sys

import numpy as np

from evvo.resources import library_versions


def test_library_versions_name_what_is_installed():
    versions = library_versions()
    assert versions["numpy"] == np.__version__
    assert versions["python"].count(".") == 2
    assert set(versions) >= {"opencv", "gtsam", "torch", "scipy", "h5py", "evvo"}
    assert versions["opencv"] and versions["torch"]
    assert all(v is None or isinstance(v, str) for v in versions.values())


def test_library_versions_import_nothing():
    code = (
        "import sys; from evvo.resources import library_versions; v = library_versions(); "
        "print(v['torch'] is not None, 'torch' in sys.modules, 'cv2' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "False", "False"]


def test_source_commit_names_this_checkout():
    from pathlib import Path

    from evvo.resources import source_commit

    commit = source_commit()
    root = Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():
        assert commit is None
        return
    head = subprocess.run(
        ["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    assert commit.split("+")[0] == head
    assert library_versions()["evvo_commit"] == commit
