"""Corpus fixtures: the IEMOCAP miniature, written once per session."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from iemocap_fixture import DialogTruth, make_iemocap  # noqa: E402


@pytest.fixture(scope="session")
def iemocap(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, DialogTruth]]:
    root = tmp_path_factory.mktemp("iemocap")
    return root, make_iemocap(root)
