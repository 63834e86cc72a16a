"""A small real frame set, mined once per session from Meta-World (16 px: the encoders' tests
train on it within seconds)."""

from __future__ import annotations

from pathlib import Path

import pytest

from modec.encoders.frames import FrameSet, MiningPlan, mine

TASKS = ("reach-v3", "button-press-v3", "drawer-close-v3", "door-lock-v3")
PLAN = MiningPlan(tasks=TASKS, frames=480, image_size=16, episode_steps=60, every=3, seed=3)


@pytest.fixture(scope="session")
def mined(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    folder = tmp_path_factory.mktemp("frames") / "set"
    return folder, mine(PLAN, folder, workers=2)


@pytest.fixture(scope="session")
def frame_set(mined: tuple[Path, dict]) -> FrameSet:
    return FrameSet.load(mined[0])
