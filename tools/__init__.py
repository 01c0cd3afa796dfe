"""The ``skydodge`` command line and the plain functions behind it."""

import sys


def cli_argv(*args: str) -> list[str]:
    """``skydodge ARGS`` as a child process of this interpreter (the venv it runs in, no PATH lookup)."""
    return [sys.executable, "-m", "skydodge.tools.cli", *args]
