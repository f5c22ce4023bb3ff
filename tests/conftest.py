"""Shared test helpers."""

from __future__ import annotations

import os

import pytest

# The kernel with the design loop innermost (hessdsl.solve.lanes) only where a test asks for it
# (tests/test_lanes.py): elsewhere a sweep of a structure of a test's own would start a build
# of its library in a process of its own, which competes with the tests for the two cores.
os.environ.setdefault("HESS_NO_LANES", "1")


@pytest.fixture
def run_cli(capsys):
    """Run a `hess` command through hessdsl.cli.main in this process: (code, stdout, stderr)."""
    from hessdsl.cli import main

    def run(*args):
        try:
            code = main([str(a) for a in args])
        except SystemExit as exc:  # argparse
            code = exc.code
        out = capsys.readouterr()
        return code, out.out, out.err

    return run
