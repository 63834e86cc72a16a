"""The small real frame set the encoders' tests train on (16 px: they learn within seconds); the
session fixtures ``mined`` and ``frame_set`` in tests/conftest.py mine it once. (Not a conftest.py:
the suite's modules import the root one as ``conftest``.)"""

from __future__ import annotations

from modec.encoders.frames import MiningPlan

TASKS = ("reach-v3", "button-press-v3", "drawer-close-v3", "door-lock-v3")
PLAN = MiningPlan(tasks=TASKS, frames=480, image_size=16, episode_steps=60, every=3, seed=3)
