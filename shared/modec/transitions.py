"""The transition schema: one spec per policy gives the wire columns and the replay columns.

Every transition carries the core columns (the step itself, its constraint, the latency charged
per component, the miss flag, the executed fraction and the policy version); a policy adds the
columns that say what it executed (a module mask, a width ratio, a depth). The actor's batcher
fills them, the wire validates them against the spec on arrival, and the replay stores every one
of them: nothing is validated only to be dropped.

The learner adds columns it knows from the batch header rather than from each row (the device),
so the replay can tell whose latency a row measured without the wire repeating it per row.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from modec.emulation.devices import COMPONENTS

LATENCY_COLUMNS = tuple(f"{component}_ms" for component in COMPONENTS)
"""Charged latency per component (encoder, selection, adapter, base), in ms."""


@dataclass(frozen=True)
class Column:
    """One per-row field: ``dtype`` (numpy name) and the shape of one row (``()`` for a scalar)."""

    name: str
    dtype: str
    shape: tuple[int, ...] = ()
    doc: str = ""

    def __post_init__(self) -> None:
        np.dtype(self.dtype)  # an unknown dtype fails here, at definition
        if any(d < 1 for d in self.shape):
            raise ValueError(f"column {self.name}: every dimension must be >= 1, got {self.shape}")


def core_columns(obs_dim: int, action_dim: int, obs_dtype: str = "float32") -> tuple[Column, ...]:
    """The columns every policy's transitions carry, in wire order."""
    return (
        Column("env_step", "int64", doc="the actor's step counter"),
        Column("task_id", "int32", doc="index into the run's task set"),
        Column("obs", obs_dtype, (obs_dim,), "state (or frame) followed by the task one-hot"),
        Column("action", "float32", (action_dim,), "what the environment received (the held action on a miss)"),
        Column(
            "expert_action",
            "float32",
            (action_dim,),
            "Meta-World's scripted expert's action for obs (computed off the device's clock)",
        ),
        Column("expert_acted", "bool", doc="the expert's action was executed instead of the policy's (DAgger)"),
        Column("reward", "float32"),
        Column("next_obs", obs_dtype, (obs_dim,)),
        Column("terminated", "bool"),
        Column("truncated", "bool"),
        Column("constraint_ms", "float32", doc="the step's inference-time constraint"),
        *(Column(name, "float32", doc=f"charged {name[:-3]} latency") for name in LATENCY_COLUMNS),
        Column("deadline_miss", "bool", doc="decision latency exceeded the constraint"),
        Column("executed_fraction", "float32", doc="share of the optional network that ran"),
        Column("policy_version", "int64", doc="version of the weights the actor acted with"),
    )


LEARNER_COLUMNS = (Column("device_id", "int8", doc="index of the actor's device in modec.emulation.devices.PROFILES"),)
"""Replay-only columns the learner fills from the batch header."""


@dataclass(frozen=True)
class TransitionSpec:
    """The ordered wire columns of one policy's transitions, and the replay columns they become.

    ``core`` comes from :func:`core_columns`; ``executed`` are the policy's own columns (what it
    executed); ``learner`` the replay-only columns the learner fills.
    """

    core: tuple[Column, ...]
    executed: tuple[Column, ...] = ()
    learner: tuple[Column, ...] = LEARNER_COLUMNS
    _by_name: Mapping[str, Column] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        names = [c.name for c in self.replay]
        duplicated = sorted({n for n in names if names.count(n) > 1})
        if duplicated:
            raise ValueError(f"transition columns named twice: {duplicated}")
        object.__setattr__(self, "_by_name", {c.name: c for c in self.replay})

    @classmethod
    def of(
        cls, obs_dim: int, action_dim: int, executed: Iterable[Column] = (), obs_dtype: str = "float32"
    ) -> TransitionSpec:
        """The core columns followed by a policy's ``executed`` columns."""
        return cls(core=core_columns(obs_dim, action_dim, obs_dtype), executed=tuple(executed))

    @property
    def wire(self) -> tuple[Column, ...]:
        return (*self.core, *self.executed)

    @property
    def replay(self) -> tuple[Column, ...]:
        return (*self.core, *self.executed, *self.learner)

    @property
    def executed_names(self) -> frozenset[str]:
        return frozenset(c.name for c in self.executed)

    @property
    def wire_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.wire)

    def __getitem__(self, name: str) -> Column:
        return self._by_name[name]

    def __contains__(self, name: object) -> bool:
        return name in self._by_name

    def allocate(self, rows: int, columns: Iterable[Column] | None = None) -> dict[str, np.ndarray]:
        """Zeroed storage for ``rows`` rows of ``columns`` (default: the wire columns)."""
        return {c.name: np.zeros((rows, *c.shape), dtype=c.dtype) for c in (self.wire if columns is None else columns)}

    def check(self, columns: Mapping[str, np.ndarray]) -> int:
        """Validate a batch's wire columns; return its row count. ValueError names the first problem.

        Exactly the spec's columns, each of its dtype and row shape, all with the same row count
        (at least one). Finite floats and non-negative counters are the wire model's own checks.
        """
        missing = [n for n in self.wire_names if n not in columns]
        extra = sorted(set(columns) - set(self.wire_names))
        if missing or extra:
            raise ValueError(f"transition columns differ from the spec: missing {missing}, unexpected {extra}")
        rows = columns["reward"].shape[0] if columns["reward"].ndim >= 1 else 0
        if rows < 1:
            raise ValueError("a transition batch needs at least one row")
        for c in self.wire:
            array = columns[c.name]
            if array.dtype.name != c.dtype:
                raise ValueError(f"{c.name} must be {c.dtype}, got {array.dtype.name}")
            if array.shape != (rows, *c.shape):
                raise ValueError(f"{c.name} has shape {array.shape}, expected {(rows, *c.shape)}")
        return rows
