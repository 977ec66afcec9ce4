"""Run the CLI in-process and collect (exit status, stdout, stderr)."""

from __future__ import annotations

import pytest

from backchannel.cli import main


def run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    try:
        code = main(list(args))
    except SystemExit as exc:
        code = exc.code
    out = capsys.readouterr()
    return int(code or 0), out.out, out.err
