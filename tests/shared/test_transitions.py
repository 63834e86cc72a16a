"""modec.transitions: the one spec behind the wire columns and the replay columns."""

from __future__ import annotations

import numpy as np
import pytest

from modec.transitions import LATENCY_COLUMNS, Column, TransitionSpec, core_columns


def test_core_columns_keep_the_constraint_latency_components_and_miss() -> None:
    names = [c.name for c in core_columns(49, 4)]
    assert LATENCY_COLUMNS == ("encoder_ms", "selection_ms", "adapter_ms", "base_ms")
    for name in ("obs", "action", "constraint_ms", *LATENCY_COLUMNS, "deadline_miss", "executed_fraction"):
        assert name in names


def test_spec_orders_core_executed_then_learner_columns() -> None:
    spec = TransitionSpec.of(49, 4, executed=[Column("width", "float32")])
    assert spec.wire_names[-1] == "width" and [c.name for c in spec.replay][-2:] == ["width", "device_id"]
    assert spec.executed_names == {"width"} and "width" in spec and spec["obs"].shape == (49,)
    storage = spec.allocate(3, spec.replay)
    assert storage["obs"].shape == (3, 49) and storage["device_id"].dtype == np.int8


def test_a_column_named_twice_or_badly_shaped_is_refused() -> None:
    with pytest.raises(ValueError, match="named twice"):
        TransitionSpec.of(49, 4, executed=[Column("obs", "float32")])
    with pytest.raises(ValueError, match=">= 1"):
        Column("mask", "bool", (4, 0))
    with pytest.raises(TypeError):
        Column("mask", "no-such-dtype")


def test_check_returns_the_row_count_and_names_the_first_problem() -> None:
    spec = TransitionSpec.of(41, 4)
    columns = spec.allocate(7)
    assert spec.check(columns) == 7
    columns["reward"] = columns["reward"][:0]
    with pytest.raises(ValueError, match="at least one row"):
        spec.check(columns)
