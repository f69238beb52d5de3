"""Shared test helpers.

Files from the authors live in ``../shared`` beside the checkout (never copied into the repo). A
test that needs one asks for ``shared_file``: on a user's fresh clone without ``../shared`` it
skips with the reason, and under ``CI=true`` (where ``../shared`` always exists) it fails, so no
check is ever skipped silently. ``EVLOC_SHARED`` may point elsewhere.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


def import_experiment(name: str):
    """The module ``experiments/<name>.py`` (experiments/ is not a package; sys.path is restored)."""
    import importlib
    import sys

    folder = str(REPO_ROOT / "experiments")
    sys.path.insert(0, folder)
    try:
        return importlib.import_module(name)
    finally:
        sys.path.remove(folder)


def shared_dir() -> Path:
    return Path(os.environ.get("EVLOC_SHARED", REPO_ROOT.parent / "shared"))


@pytest.fixture
def shared_file():
    """Return a function ``rel -> Path`` for a file under ``../shared`` (skip or fail if absent)."""

    def get(rel: str) -> Path:
        path = shared_dir() / rel
        if path.exists():
            return path
        reason = f"{path} is missing (the authors' fixtures live in ../shared beside the checkout)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(reason + "; CI always has it, so this is an error")
        pytest.skip(reason)

    return get
