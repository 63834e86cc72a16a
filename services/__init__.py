"""The modec processes (``modec up``, actor, learner, budget, ...): wiring only; the library is ``modec``."""

import os

# One OpenBLAS thread per process, set before anything imports numpy: every process here shares a
# few cores with several others, and an actor's batch-1 numpy products are slower through
# OpenBLAS's thread pool (raw actor steps/s, measured: 1019 with the pool, 1404 without).
# torch's own threads are each service's --torch-threads. A value already set is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
