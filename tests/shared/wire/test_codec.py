"""Tests for modec.wire: the codec, the message models and the array wire form."""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np
import pytest

from modec.errors import (
    InvalidMessage,
    MalformedPayload,
    PayloadTooLarge,
    SchemaVersionMismatch,
    WireError,
)
from modec.transitions import Column, TransitionSpec
from modec.wire.arrays import pack_array, unpack_array
from modec.wire.codec import decode, encode
from modec.wire.models import (
    ActorStats,
    BudgetChunk,
    BudgetRequest,
    Credits,
    LearnerStats,
    Message,
    TransitionBatch,
    Weights,
)

N, OBS_DIM, ACTION_DIM = 32, 49, 4


SPEC = TransitionSpec.of(OBS_DIM, ACTION_DIM, executed=[Column("module_mask", "bool", (4, 4))])


def transition_columns(n: int = N, seed: int = 0) -> dict[str, np.ndarray]:
    """Realistic columns of a static-policy batch (10 tasks: obs is 39 + 10 wide)."""
    rng = np.random.default_rng(seed)
    return {
        "env_step": np.arange(100, 100 + n, dtype=np.int64),
        "task_id": rng.integers(0, 10, n).astype(np.int32),
        "obs": rng.standard_normal((n, OBS_DIM)).astype(np.float32),
        "action": rng.uniform(-1, 1, (n, ACTION_DIM)).astype(np.float32),
        "expert_action": rng.uniform(-1, 1, (n, ACTION_DIM)).astype(np.float32),
        "expert_acted": rng.random(n) < 0.4,
        "reward": rng.standard_normal(n).astype(np.float32),
        "next_obs": rng.standard_normal((n, OBS_DIM)).astype(np.float32),
        "terminated": rng.random(n) < 0.1,
        "truncated": rng.random(n) < 0.1,
        "constraint_ms": rng.uniform(8, 16, n).astype(np.float32),
        "encoder_ms": np.zeros(n, dtype=np.float32),
        "selection_ms": rng.uniform(2, 3, n).astype(np.float32),
        "adapter_ms": np.full(n, 0.5, dtype=np.float32),
        "base_ms": rng.uniform(4, 12, n).astype(np.float32),
        "deadline_miss": rng.random(n) < 0.3,
        "executed_fraction": rng.uniform(0, 1, n).astype(np.float32),
        "policy_version": np.full(n, 3, dtype=np.int64),
        "module_mask": rng.random((n, 4, 4)) < 0.5,
    }


def transition_fields(n: int = N, seed: int = 0, **columns: np.ndarray) -> dict[str, Any]:
    """Keyword arguments of a realistic TransitionBatch, with ``columns`` replaced."""
    return {
        "actor_id": "orin-0",
        "incarnation": "c0ffee",
        "device": "orin",
        "policy": "static",
        "seq": 7,
        "sent_at": 1_700_000_000.123456,
        "columns": {**transition_columns(n, seed), **columns},
    }


def transition_dict(columns: dict[str, Any] | None = None, **overrides: Any) -> dict[str, Any]:
    """The msgpack-level dict of a valid TransitionBatch, with raw header fields and raw columns overridden."""
    raw = TransitionBatch(**transition_fields()).model_dump(mode="python")
    raw.update(overrides)
    raw["columns"].update(columns or {})
    return raw


def decode_raw(raw: Any, model: type[Message] = TransitionBatch) -> Message:
    return decode(msgpack.packb(raw, use_bin_type=True), model)


# --- round trips -----------------------------------------------------------------------------


def test_transition_batch_round_trip_is_bit_exact() -> None:
    fields = transition_fields()
    # values whose bits would change under any float conversion
    fields["columns"]["obs"][0, :4] = [
        np.float32(1e-45),
        np.float32(-0.0),
        np.float32(3.4e38),
        np.nextafter(1, 2, dtype=np.float32),
    ]
    batch = TransitionBatch(**fields)
    out = decode(encode(batch), TransitionBatch)
    assert out.size == N
    assert (out.actor_id, out.device, out.policy, out.seq, out.sent_at) == (
        "orin-0",
        "orin",
        "static",
        7,
        1_700_000_000.123456,
    )
    assert list(out.columns) == list(fields["columns"])
    for name, expected in fields["columns"].items():
        got = out[name]
        assert got.dtype == expected.dtype and got.shape == expected.shape, name
        assert got.tobytes() == expected.tobytes(), name
    assert SPEC.check(out.columns) == N


def test_single_step_batch_round_trips() -> None:
    out = decode(encode(TransitionBatch(**transition_fields(n=1))), TransitionBatch)
    assert out.size == 1 and out["obs"].shape == (1, OBS_DIM)


def test_weights_round_trip() -> None:
    tensors = bytes(range(256)) * 1000
    weights = Weights(
        learner_started_at=1.0, version=12, learner_step=3400, policy="static", published_at=1.5, tensors=tensors
    )
    out = decode(encode(weights), Weights)
    assert out == weights and out.tensors == tensors


@pytest.mark.parametrize(
    "message",
    [
        Credits(actor_id="xavier-3", incarnation="c0ffee", granted_env_steps=4096),
        BudgetRequest(actor_id="nano-0", device="nano", start_seq=512, count=256, full_latency_ms=36.0),
        ActorStats(
            actor_id="orin-0",
            incarnation="c0ffee",
            device="orin",
            env_step=2000,
            target_env_steps=5000,
            episodes=4,
            transitions_sent=1990,
            deadline_misses=37,
            budget_default_steps=12,
            policy_version=5,
            success_rate=0.25,
            done=True,
        ),
        LearnerStats(
            learner_step=99,
            transitions_received=2000,
            transitions_received_session=1500,
            transitions_rejected=1,
            updates=166,
            updates_due=170,
            policy_version=4,
            updates_per_s=97.5,
        ),
    ],
    ids=lambda m: m.KIND,
)
def test_scalar_messages_round_trip(message: Message) -> None:
    assert decode(encode(message), type(message)) == message


def test_budget_chunk_round_trip_is_bit_exact() -> None:
    constraints = np.random.default_rng(1).uniform(8, 16, 4096).astype(np.float32)
    chunk = BudgetChunk(
        actor_id="orin-0",
        preset="orin-12-2",
        resample="step",
        start_seq=256,
        constraints_ms=constraints,
    )
    out = decode(encode(chunk), BudgetChunk)
    assert (out.actor_id, out.preset, out.resample, out.start_seq) == (
        "orin-0",
        "orin-12-2",
        "step",
        256,
    )
    assert out.constraints_ms.dtype == np.float32 and out.constraints_ms.tobytes() == constraints.tobytes()


def test_encoded_arrays_are_plain_msgpack_not_pickles() -> None:
    raw = msgpack.unpackb(encode(TransitionBatch(**transition_fields())), raw=False)
    assert raw["kind"] == "transition_batch" and raw["schema_version"] == TransitionBatch.SCHEMA_VERSION
    obs = raw["columns"]["obs"]
    assert obs == {"dtype": "<f4", "shape": [N, OBS_DIM], "data": obs["data"]}
    assert isinstance(obs["data"], bytes) and len(obs["data"]) == N * OBS_DIM * 4


def test_numpy_scalars_are_converted_to_python_values() -> None:
    credits = Credits(actor_id="a", incarnation="c0ffee", granted_env_steps=np.int64(5))
    assert type(credits.granted_env_steps) is int
    assert decode(encode(credits), Credits).granted_env_steps == 5
    stats = LearnerStats(
        learner_step=np.int32(1),
        transitions_received=np.uint64(2),
        transitions_received_session=np.uint16(2),
        transitions_rejected=np.int8(0),
        updates=np.int16(1),
        updates_due=np.uint32(2),
        policy_version=np.int64(0),
        updates_per_s=np.float32(1.5),
    )
    assert type(stats.updates_per_s) is float and type(stats.transitions_received) is int
    assert decode(encode(stats), LearnerStats) == stats


def test_numpy_scalar_with_a_fraction_is_rejected() -> None:
    with pytest.raises(ValueError, match="fractional"):
        Credits(actor_id="a", incarnation="c0ffee", granted_env_steps=np.float64(5.5))


# --- rejections: before and while unpacking --------------------------------------------------


def test_truncated_payload_is_malformed() -> None:
    payload = encode(TransitionBatch(**transition_fields()))
    for cut in (0, 1, 10, len(payload) // 2, len(payload) - 1):
        with pytest.raises(MalformedPayload):
            decode(payload[:cut], TransitionBatch)


def test_oversized_payload_is_refused_before_unpacking() -> None:
    # garbage that is also too large: a size check after unpacking would say MalformedPayload
    with pytest.raises(PayloadTooLarge):
        decode(b"\xc1" * (Credits.max_bytes() + 1), Credits)
    payload = encode(Credits(actor_id="a", incarnation="c0ffee", granted_env_steps=1))
    with pytest.raises(PayloadTooLarge):
        decode(payload, Credits, max_bytes=len(payload) - 1)
    assert decode(payload, Credits, max_bytes=len(payload)).granted_env_steps == 1


def test_a_valid_message_over_its_type_cap_is_refused() -> None:
    tensors = b"\0" * (LearnerStats.max_bytes() + 1)
    weights = encode(
        Weights(learner_started_at=1.0, version=0, learner_step=0, policy="static", published_at=0.0, tensors=tensors)
    )
    assert decode(weights, Weights).tensors == tensors  # Weights has a 256 MiB cap
    with pytest.raises(PayloadTooLarge):
        decode(weights, LearnerStats)


@pytest.mark.parametrize("garbage", [b"\xc1", b"\xc1\xc1\xc1\xc1", b"\x81\xc1\x00", b"\xff" * 64, bytes(range(256))])
def test_garbage_bytes_are_malformed(garbage: bytes) -> None:
    with pytest.raises(MalformedPayload):
        decode(garbage, Credits)


def test_trailing_bytes_are_malformed() -> None:
    with pytest.raises(MalformedPayload):
        decode(encode(Credits(actor_id="a", incarnation="c0ffee", granted_env_steps=1)) + b"\x00", Credits)


@pytest.mark.parametrize("top", [[1, 2, 3], "credits", 5, None, b"bytes"])
def test_wrong_top_level_type_is_malformed(top: Any) -> None:
    with pytest.raises(MalformedPayload, match="top level must be a map"):
        decode_raw(top, Credits)


def test_non_string_map_key_is_malformed() -> None:
    with pytest.raises(MalformedPayload):
        decode(msgpack.packb({1: "x", "kind": "credits"}), Credits)


def test_wrong_kind_is_invalid() -> None:
    payload = encode(Credits(actor_id="a", incarnation="c0ffee", granted_env_steps=1))
    with pytest.raises(InvalidMessage, match="transition_batch"):
        decode(payload, TransitionBatch)
    with pytest.raises(InvalidMessage):
        decode_raw({"actor_id": "a", "granted_env_steps": 1, "schema_version": 1}, Credits)


def test_wrong_schema_version_is_a_mismatch() -> None:
    raw = Credits(actor_id="a", incarnation="c0ffee", granted_env_steps=1).model_dump(mode="python")
    for version in (Credits.SCHEMA_VERSION + 1, 0, None, str(Credits.SCHEMA_VERSION)):
        raw["schema_version"] = version
        with pytest.raises(SchemaVersionMismatch):
            decode_raw(raw, Credits)
    del raw["schema_version"]
    with pytest.raises(SchemaVersionMismatch):
        decode_raw(raw, Credits)


def test_every_rejection_is_a_wire_error() -> None:
    assert all(
        issubclass(e, WireError) for e in (PayloadTooLarge, MalformedPayload, SchemaVersionMismatch, InvalidMessage)
    )


# --- rejections: validation of the decoded map ------------------------------------------------


def _with_array(name: str, array: np.ndarray) -> dict[str, Any]:
    return transition_dict(columns={name: pack_array(array)})


@pytest.mark.parametrize("name", ["obs", "next_obs", "reward", "constraint_ms", "base_ms", "action"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_and_infinity_are_invalid(name: str, bad: float) -> None:
    array = transition_columns()[name].copy()
    array.flat[len(array.flat) // 2] = bad
    with pytest.raises(InvalidMessage, match=name):
        decode_raw(_with_array(name, array))
    with pytest.raises(ValueError, match="NaN"):  # constructing it locally fails the same way
        TransitionBatch(**transition_fields(**{name: array}))


@pytest.mark.parametrize(
    ("name", "shape"),
    [
        ("obs", (N - 1, OBS_DIM)),
        ("action", (N + 1, ACTION_DIM)),
        ("terminated", (N - 1,)),
        ("module_mask", (N - 1, 4, 4)),
        ("reward", (N, 1)),
        ("env_step", ()),
    ],
)
def test_inconsistent_row_counts_are_invalid(name: str, shape: tuple[int, ...]) -> None:
    dtype = transition_columns()[name].dtype
    with pytest.raises(InvalidMessage, match=name):
        decode_raw(_with_array(name, np.zeros(shape, dtype=dtype)))


@pytest.mark.parametrize(
    ("name", "shape"),
    [("next_obs", (N, OBS_DIM - 1)), ("env_step", (N, 1)), ("obs", (N, OBS_DIM, 1)), ("module_mask", (N, 16))],
)
def test_a_row_shape_other_than_the_specs_is_refused_by_the_spec(name: str, shape: tuple[int, ...]) -> None:
    # the wire model cannot know a policy's row shapes; the learner's spec check does
    dtype = transition_columns()[name].dtype
    decoded = decode_raw(_with_array(name, np.zeros(shape, dtype=dtype)))
    with pytest.raises(ValueError, match=f"{name} has shape"):
        SPEC.check(decoded.columns)


def test_missing_and_unexpected_columns_are_refused_by_the_spec() -> None:
    columns = transition_columns()
    del columns["constraint_ms"]
    columns["surprise"] = np.zeros(N, dtype=np.float32)
    decoded = TransitionBatch(**transition_fields(**columns) | {"columns": columns})
    with pytest.raises(ValueError, match=r"missing \['constraint_ms'\], unexpected \['surprise'\]"):
        SPEC.check(decoded.columns)


def test_empty_batch_is_invalid() -> None:
    columns = {k: v[:0] for k, v in transition_columns().items()}
    with pytest.raises(ValueError, match="non-empty"):
        TransitionBatch(**transition_fields() | {"columns": columns})
    with pytest.raises(ValueError, match="columns"):
        TransitionBatch(**transition_fields() | {"columns": {}})


@pytest.mark.parametrize(
    ("name", "dtype"),
    [
        ("obs", np.float64),
        ("action", np.float16),
        ("env_step", np.int32),
        ("task_id", np.int64),
        ("terminated", np.uint8),
        ("reward", np.float64),
    ],
)
def test_wrong_dtype_is_refused_by_the_spec(name: str, dtype: type) -> None:
    decoded = decode_raw(_with_array(name, transition_columns()[name].astype(dtype)))
    with pytest.raises(ValueError, match=f"{name} must be"):
        SPEC.check(decoded.columns)


@pytest.mark.parametrize("dtype", ["|O", "<U4", "|S4", "|V4", "<M8[s]", "not-a-dtype", "", 5, 1.5, True])
def test_object_and_unknown_dtypes_are_invalid(dtype: Any) -> None:
    obs = {"dtype": dtype, "shape": [N, OBS_DIM], "data": b"\0" * (N * OBS_DIM * 4)}
    with pytest.raises(InvalidMessage, match="obs"):
        decode_raw(transition_dict(columns={"obs": obs}))


def test_pack_array_refuses_object_dtype() -> None:
    with pytest.raises(ValueError, match="cannot travel"):
        pack_array(np.array([object()], dtype=object))


@pytest.mark.parametrize("delta", [-4, -1, 1, 4])
def test_byte_count_not_matching_shape_is_invalid(delta: int) -> None:
    packed = pack_array(transition_columns()["obs"])
    packed["data"] = packed["data"][:delta] if delta < 0 else packed["data"] + b"\0" * delta
    with pytest.raises(InvalidMessage, match="bytes"):
        decode_raw(transition_dict(columns={"obs": packed}))


@pytest.mark.parametrize(
    "array",
    [
        {"dtype": "<f4", "shape": [N, OBS_DIM]},  # no data
        {"dtype": "<f4", "shape": [N, OBS_DIM], "data": b"", "extra": 1},
        {"dtype": "<f4", "shape": [-N, OBS_DIM], "data": b""},
        {"dtype": "<f4", "shape": [N, 1.5], "data": b""},
        {"dtype": "<f4", "shape": "N", "data": b""},
        {"dtype": "<f4", "shape": [N, OBS_DIM], "data": "text, not bytes"},
        [1.0, 2.0],
        b"raw bytes",
    ],
)
def test_malformed_array_maps_are_invalid(array: Any) -> None:
    with pytest.raises(InvalidMessage, match="obs"):
        decode_raw(transition_dict(columns={"obs": array}))


def test_bool_in_array_shape_is_a_wire_error() -> None:
    # msgpack true is a Python bool, which isinstance(..., int) accepts; numpy's reshape then raises
    # TypeError, which pydantic does not turn into a ValidationError.
    obs = {"dtype": "<f4", "shape": [N, True], "data": b"\0" * (N * 4)}
    with pytest.raises(WireError):
        decode_raw(transition_dict(columns={"obs": obs}))


def test_structured_dtype_with_out_of_range_offset_is_a_wire_error() -> None:
    # np.dtype(map) raises OverflowError here, which unpack_array does not catch.
    dtype = {"names": ["a"], "formats": ["<f4"], "offsets": [2**63]}
    obs = {"dtype": dtype, "shape": [N, OBS_DIM], "data": b"\0" * (N * OBS_DIM * 4)}
    with pytest.raises(WireError):
        decode_raw(transition_dict(columns={"obs": obs}))


def test_unpack_array_checks_byte_count_and_shape() -> None:
    array = np.arange(12, dtype=np.int16).reshape(3, 4)
    out = unpack_array(pack_array(array))
    assert out.dtype == np.int16 and out.shape == (3, 4) and (out == array).all()
    # a non-contiguous view travels as its contiguous copy
    out = unpack_array(pack_array(array.T))
    assert out.shape == (4, 3) and (out == array.T).all()
    with pytest.raises(ValueError, match="needs 24"):
        unpack_array({"dtype": "<i2", "shape": [3, 4], "data": b"\0" * 23})


@pytest.mark.parametrize("seq", [-1, -(2**40)])
def test_negative_seq_is_invalid(seq: int) -> None:
    with pytest.raises(InvalidMessage, match="seq"):
        decode_raw(transition_dict(seq=seq))


def test_extra_unknown_field_is_invalid() -> None:
    with pytest.raises(InvalidMessage, match="surprise"):
        decode_raw(transition_dict(surprise=1))
    raw = Credits(actor_id="a", incarnation="c0ffee", granted_env_steps=1).model_dump(mode="python") | {"surprise": 1}
    with pytest.raises(InvalidMessage, match="surprise"):
        decode_raw(raw, Credits)


def test_missing_field_is_invalid() -> None:
    raw = transition_dict()
    del raw["seq"]
    with pytest.raises(InvalidMessage, match="seq"):
        decode_raw(raw)
    raw = transition_dict()
    del raw["columns"]["reward"]
    with pytest.raises(InvalidMessage, match="reward"):
        decode_raw(raw)


def test_too_many_columns_are_invalid() -> None:
    extra = {f"c{i}": pack_array(np.zeros(N, dtype=np.float32)) for i in range(64)}
    with pytest.raises(InvalidMessage, match="columns"):
        decode_raw(transition_dict(columns=extra))


@pytest.mark.parametrize(
    ("model", "overrides", "field"),
    [
        (Credits, {"granted_env_steps": -1}, "granted_env_steps"),
        (Credits, {"granted_env_steps": "many"}, "granted_env_steps"),
        (BudgetRequest, {"count": 0}, "count"),
        (BudgetRequest, {"count": 65537}, "count"),
        (BudgetRequest, {"full_latency_ms": 0.0}, "full_latency_ms"),
        (BudgetRequest, {"full_latency_ms": float("inf")}, "full_latency_ms"),
        (BudgetRequest, {"full_latency_ms": float("nan")}, "full_latency_ms"),
        (Weights, {"tensors": b"short"}, "tensors"),
        (Weights, {"version": -1}, "version"),
        (BudgetChunk, {"resample": "hourly"}, "resample"),
        (
            BudgetChunk,
            {"constraints_ms": pack_array(np.array([10.0, -1.0], dtype=np.float32))},
            "constraints_ms",
        ),
        (
            BudgetChunk,
            {"constraints_ms": pack_array(np.array([10.0, np.nan], dtype=np.float32))},
            "constraints_ms",
        ),
        (
            BudgetChunk,
            {"constraints_ms": pack_array(np.array([10.0], dtype=np.float64))},
            "constraints_ms",
        ),
        (
            BudgetChunk,
            {"constraints_ms": pack_array(np.zeros(0, dtype=np.float32))},
            "constraints_ms",
        ),
    ],
)
def test_field_validation_rejects_bad_values(model: type[Message], overrides: dict[str, Any], field: str) -> None:
    valid: dict[type[Message], Message] = {
        Credits: Credits(actor_id="a", incarnation="c0ffee", granted_env_steps=1),
        BudgetRequest: BudgetRequest(actor_id="a", device="orin", start_seq=0, count=1, full_latency_ms=12.0),
        Weights: Weights(
            learner_started_at=1.0,
            version=1,
            learner_step=1,
            policy="static",
            published_at=0.0,
            tensors=b"12345678",
        ),
        BudgetChunk: BudgetChunk(
            actor_id="a",
            preset="orin-12-2",
            resample="episode",
            start_seq=0,
            constraints_ms=np.ones(3, dtype=np.float32),
        ),
    }
    raw = valid[model].model_dump(mode="python")
    baseline = decode_raw(raw, model)  # the unmodified map decodes
    assert model is BudgetChunk or baseline == valid[model]
    raw.update(overrides)
    with pytest.raises(InvalidMessage, match=field):
        decode_raw(raw, model)


def test_messages_are_frozen() -> None:
    credits = Credits(actor_id="a", incarnation="c0ffee", granted_env_steps=1)
    with pytest.raises(ValueError):
        credits.granted_env_steps = 2  # type: ignore[misc]


def test_huge_shape_is_a_wire_error_not_a_crash() -> None:
    raw = msgpack.unpackb(encode(TransitionBatch(**transition_fields())), raw=False)
    raw["columns"]["reward"]["shape"] = [2**62, 2**62]
    with pytest.raises(InvalidMessage):
        decode(msgpack.packb(raw, use_bin_type=True), TransitionBatch)


def test_negative_policy_version_is_rejected() -> None:
    fields = transition_fields()
    fields["columns"]["policy_version"] = fields["columns"]["policy_version"] - 5
    with pytest.raises(InvalidMessage, match="policy_version"):
        decode(encode(TransitionBatch.model_construct(**fields)), TransitionBatch)


def test_the_experts_label_travels_with_every_row_into_the_learners_replay() -> None:
    from modec.learning.ingest import Ingest
    from modec.learning.replay import ReplayBuffer
    from modec.policies import EnvSpec, get_builder
    from modec.topology import ModularNetConfig
    from modec.wire.transport import Sample

    spec = get_builder("static").spec(EnvSpec(OBS_DIM, ACTION_DIM), ModularNetConfig())
    assert spec["expert_action"].shape == (ACTION_DIM,) and spec["expert_acted"].dtype == "bool"
    columns = transition_columns()
    payload = encode(TransitionBatch(**{**transition_fields(**columns), "seq": 0}))
    decoded = decode(payload, TransitionBatch)
    assert np.array_equal(decoded["expert_action"], columns["expert_action"])
    assert np.array_equal(decoded["expert_acted"], columns["expert_acted"])
    ingest = Ingest(spec, "static")
    rows = ingest.accept(Sample("modec/r/actor/orin-0/transitions", payload), 3)
    assert rows is not None
    replay = ReplayBuffer(spec, 64, seed=0)
    replay.add(rows)
    assert np.array_equal(replay["expert_action"], columns["expert_action"])
    assert np.array_equal(replay["expert_acted"], columns["expert_acted"])
    assert ingest.received_by_task == {
        str(k): int(v) for k, v in zip(*np.unique(columns["task_id"], return_counts=True), strict=True)
    }
