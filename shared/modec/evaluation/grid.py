"""The evaluation grid: devices x constraint specs x evaluation seeds, and the order of its cells.

A cell is (run, device, constraint spec); each evaluation seed of a cell runs every task of the run
on its goals (``modec.envs.sample_goals`` of the run's seed and that evaluation seed), the same
goals in every cell, so cells compare on equal terms. What the cells recorded becomes eval.json,
eval.md and the plots in :mod:`modec.evaluation.report`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from modec.emulation.budget import DEFAULT_PRESET_BY_DEVICE, PRESETS

A12_FIXED = ("fixed:8", "fixed:10", "fixed:12", "fixed:14", "fixed:16")
"""Table A.12's constraints (Orin)."""


def a13_rows(device: str) -> tuple[str, ...]:
    """Table A.13's rows for ``device`` (Nano: the Xavier rows x2; host: fractions of its full latency)."""
    return tuple(name for name in PRESETS if name.startswith(f"{device}-"))


DEFAULT_GRID: Mapping[str, tuple[str, ...]] = {
    "orin": (*A12_FIXED, *a13_rows("orin")),
    "xavier": a13_rows("xavier"),
    "nano": a13_rows("nano"),
    "host": (DEFAULT_PRESET_BY_DEVICE["host"],),
}
"""The default state grid: Orin at A.12's fixed constraints and A.13's rows, Xavier's and Nano's rows, host."""

PIXEL_GRID: Mapping[str, tuple[str, ...]] = {"orin": ("fixed:10", "fixed:16", "orin-12-2"), "xavier": ("xavier-18-4",)}
"""A small grid for pixel runs (each pixel step costs far more here)."""


@dataclass(frozen=True)
class Cell:
    """One device under one constraint spec, on one evaluation seed's goals."""

    device: str
    constraint: str
    seed: int

    def actor_id(self, index: int) -> str:
        """The budget stream's id of this cell (a Zenoh key chunk)."""
        return f"{self.device}-c{index}-s{self.seed}"


def split_constraint(entry: str) -> tuple[str | None, str]:
    """A ``--constraints`` entry: ``SPEC`` for every device, or ``DEVICE@SPEC`` for that device only."""
    device, at, spec = entry.partition("@")
    return (device, spec) if at else (None, entry)


def grid(
    devices: Sequence[str] | None, constraints: Sequence[str] | None, seeds: int, pixels: bool = False
) -> list[Cell]:
    """Cells of every device x constraint x seed. ``constraints`` entries are a spec for every
    device or ``DEVICE@SPEC`` for one; a device with none of its own gets its row of the default
    grid. Without ``devices``, the devices named by ``DEVICE@SPEC`` entries, else the default grid's."""
    base = PIXEL_GRID if pixels else DEFAULT_GRID
    entries = [split_constraint(c) for c in constraints or ()]
    named = list(dict.fromkeys(d for d, _ in entries if d is not None))
    chosen = list(devices) if devices else (named or list(base))
    cells = []
    for device in chosen:
        specs = [spec for d, spec in entries if d in (None, device)]
        if not specs:
            specs = list(base.get(device, (DEFAULT_PRESET_BY_DEVICE[device],)))
        cells += [Cell(device, spec, seed) for spec in specs for seed in range(seeds)]
    return cells


def constraint_order(spec: str) -> tuple[int, float, str]:
    """Fixed constraints first, then the rest, each by its nominal value."""
    kind, _, rest = spec.partition(":")
    if kind == "fixed":
        return (0, float(rest.rstrip("x")), spec)
    numbers = [p for p in spec.replace(":", "-").split("-") if p.replace(".", "", 1).isdigit()]
    return (1, float(numbers[0]) if numbers else 0.0, spec)


__all__ = [
    "A12_FIXED",
    "DEFAULT_GRID",
    "PIXEL_GRID",
    "Cell",
    "a13_rows",
    "constraint_order",
    "grid",
    "split_constraint",
]
