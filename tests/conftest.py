"""Shared test helpers."""

from __future__ import annotations

import pytest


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
