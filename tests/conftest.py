"""Fixtures shared by the test files."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def straight_run(tmp_path_factory):
    """A tiny door-close-v3 state SAC run (tests._tiny), trained once per session:
    ``(run directory, result dict)``."""
    pytest.importorskip("metaworld")
    from tests._tiny import straight_run

    return straight_run(tmp_path_factory)
