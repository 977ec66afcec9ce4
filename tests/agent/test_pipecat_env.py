"""The Pipecat processor's tests (test_pipecat.py), run from .venv in their own environment.

pipecat-ai pins protobuf < 7 and soundfile 0.13, below what .venv holds, so `make test` gives the
extra ``backchannel[pipecat]`` an environment of its own, .venv-pipecat (as .venv-peers for d3rlpy).
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def pipecat_python() -> Path:
    path = Path(os.environ.get("BACKCHANNEL_PIPECAT_PYTHON", ROOT / ".venv-pipecat" / "bin" / "python"))
    if not path.exists():
        raise RuntimeError(f"{path}: the Pipecat environment is missing; `make test` (or `make pipecat`) creates it")
    return path


def test_the_pipecat_processor_passes_its_tests_in_its_environment() -> None:
    if importlib.util.find_spec("pipecat") is not None:
        pytest.skip("pipecat-ai is installed here: test_pipecat.py runs in this session")
    argv = [str(pipecat_python()), "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/agent/test_pipecat.py"]
    done = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=1200, check=False)
    summary = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else ""
    assert done.returncode == 0, done.stdout[-6000:] + done.stderr[-3000:]
    assert " passed" in summary and "skipped" not in summary and "deselected" not in summary, summary
