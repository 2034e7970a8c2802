"""Real MCAP recordings by other people, read in place from ``../shared/fixtures``.

They are never copied into the repository. Where the folder is absent (a user's machine)
the tests that need them skip; under ``CI=true`` a missing fixture fails the test instead,
so CI cannot pass without having read the real files.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

FIXTURES = Path(__file__).resolve().parents[2] / "shared" / "fixtures"
#: The topic map of the Nav2 TurtleBot fixtures (no haptic device, no depth camera).
NAV2_MAP = {"robot_pose": "/odom", "human_pose": "/amcl_pose", "robot_cmd": "/odom",
            "haptic": None, "depth": None}


def fixture(name: str) -> Path:
    """Path of a real fixture; skip without it (fail under ``CI=true``)."""
    path = FIXTURES / name
    if not path.is_file():
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"real fixture {path} is missing (CI=true requires ../shared/fixtures)")
        pytest.skip(f"real fixture {path} not available")
    return path
