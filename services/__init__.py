"""The modec processes (``modec up``, actor, learner, budget, ...): wiring only; the library is ``modec``."""

import os
import warnings

# One OpenBLAS thread per process, set before anything imports numpy: every process here shares a
# few cores with several others, and an actor's batch-1 numpy products are slower through
# OpenBLAS's thread pool (raw actor steps/s, measured: 1019 with the pool, 1404 without).
# torch's own threads are each service's --torch-threads. A value already set is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# A process started as `python -m services.cli` (modec study's runs, the tests) forks its services
# from multiprocessing's fork server, which has services.cli loaded; before each child's target,
# multiprocessing runs the parent's main module again as __mp_main__, and runpy warns once per child
# that the module is already imported. Harmless here (the target is services.process's, nothing is
# looked up in __mp_main__), and it was six lines of noise at every start of a run.
warnings.filterwarnings(
    "ignore",
    message=r"'services\.cli' found in sys\.modules after import of package 'services'",
    category=RuntimeWarning,
)
