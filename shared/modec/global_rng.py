"""NumPy's global generator (``np.random.seed``, ``np.random.uniform``...) is one per process.

Meta-World draws a task's 50 goal variations from it (seeding it, restoring it after), rliable
draws its bootstrap resamples from it. Whoever seeds it and draws from it holds :data:`LOCK`
meanwhile, so that two such users on different threads (an env built in the background while
another builds, a report's bootstrap beside them) never interleave their draws: interleaved, each
gets other numbers than alone, and Meta-World refuses a task whose 50 goals are not distinct.
Code that is not the project's cannot take the lock: Hypothesis seeds the generator for every
example it runs, so a test builds its envs before it fuzzes.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

LOCK = threading.RLock()
"""Held while NumPy's global generator is seeded and drawn from."""


@contextmanager
def seeded(seed: int) -> Iterator[None]:
    """The global generator seeded with ``seed`` inside, as it was outside; :data:`LOCK` held."""
    with LOCK:
        state = np.random.get_state()
        np.random.seed(seed)
        try:
            yield
        finally:
            np.random.set_state(state)
