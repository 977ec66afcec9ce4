"""Run code in the peer environment (.venv-peers: d3rlpy and its pinned gymnasium), made by `make test`."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent


def peer_python() -> Path:
    path = Path(os.environ.get("BACKCHANNEL_PEER_PYTHON", ROOT / ".venv-peers" / "bin" / "python"))
    if not path.exists():
        raise RuntimeError(f"{path}: the peer environment is missing; `make test` (or `make peers`) creates it")
    return path


def run_peer(code: str, timeout: float = 600) -> Any:
    """Run ``code`` in the peer environment; it must print one JSON object as its last line."""
    done = subprocess.run(
        [str(peer_python()), "-W", "ignore", "-c", code], capture_output=True, text=True, timeout=timeout, check=False
    )
    if done.returncode != 0:
        raise RuntimeError(f"peer code failed ({done.returncode}):\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])
