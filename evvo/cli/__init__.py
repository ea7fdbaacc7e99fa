"""The ``evvo`` command line: parse arguments, call one library function, print the result.

One module per command group (``sequences``, ``run``, ``evaluate``, ``train``, ``bench``), all
registered on the app of :mod:`evvo.cli.base`, which also maps evvo's errors to exit codes: 0
success; 1 runtime failure or internal error; 2 bad input (file, HDF5 path, config key). Errors
print one line on stderr; ``--debug`` adds the traceback.
"""

from __future__ import annotations

# importing a command module registers its commands, listed in --help in this order (data flow)
# isort: off
from evvo.cli import sequences, run, evaluate, train, bench  # noqa: F401

# isort: on
from evvo.cli.base import app

__all__ = ["app", "main"]


def main() -> None:
    """Console-script entry point."""
    app()
