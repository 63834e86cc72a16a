"""modec.evaluation.grid: the default grid, DEVICE@SPEC entries and the order of constraints."""

from __future__ import annotations

from modec.evaluation.grid import DEFAULT_GRID, constraint_order, grid


def test_the_default_grid_is_the_seeds_tables() -> None:
    assert DEFAULT_GRID["orin"][:5] == ("fixed:8", "fixed:10", "fixed:12", "fixed:14", "fixed:16")
    assert DEFAULT_GRID["orin"][5:] == ("orin-10-2", "orin-12-1", "orin-12-2", "orin-12-4", "orin-14-2")
    assert DEFAULT_GRID["xavier"] == ("xavier-15-4", "xavier-18-1.5", "xavier-18-4", "xavier-18-6", "xavier-21-4")
    assert len(DEFAULT_GRID["nano"]) == 5 and DEFAULT_GRID["host"] == ("host-1-0.1",)
    cells = grid(None, None, seeds=3)
    assert len(cells) == 3 * (10 + 5 + 5 + 1)
    custom = grid(["orin", "nano"], ["fixed:9", "normal:9:3"], seeds=2)
    assert [(c.device, c.constraint, c.seed) for c in custom][:3] == [
        ("orin", "fixed:9", 0),
        ("orin", "fixed:9", 1),
        ("orin", "normal:9:3", 0),
    ]
    assert len({c.actor_id(i) for i, c in enumerate(custom)}) == len(custom)


def test_device_at_spec_entries_give_each_device_its_own_constraints() -> None:
    cells = grid(None, ["orin@fixed:8", "orin@orin-12-2", "xavier@xavier-15-4"], seeds=1)
    assert [(c.device, c.constraint) for c in cells] == [
        ("orin", "fixed:8"),
        ("orin", "orin-12-2"),
        ("xavier", "xavier-15-4"),
    ]
    mixed = grid(["orin", "nano"], ["fixed:20", "orin@fixed:8"], seeds=1)
    assert [(c.device, c.constraint) for c in mixed] == [
        ("orin", "fixed:20"),
        ("orin", "fixed:8"),
        ("nano", "fixed:20"),
    ]
    own = grid(["orin", "nano"], ["orin@fixed:8"], seeds=1)  # nano has none of its own: its default row
    assert [c.constraint for c in own if c.device == "nano"] == list(DEFAULT_GRID["nano"])


def test_fixed_constraints_come_first_each_by_its_value() -> None:
    specs = ["orin-12-2", "fixed:16", "orin-10-2", "fixed:8", "normal:9:3"]
    assert sorted(specs, key=constraint_order) == ["fixed:8", "fixed:16", "normal:9:3", "orin-10-2", "orin-12-2"]
