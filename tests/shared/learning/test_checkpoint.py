import json
from pathlib import Path

import pytest
import safetensors.torch
import torch

import modec.learning.checkpoint as checkpoint
from modec.errors import ConfigError
from modec.learning.checkpoint import (
    METADATA_FILE,
    TENSORS_FILE,
    flatten_state,
    load_checkpoint,
    save_checkpoint,
    unflatten_state,
)


def nested_state() -> dict:
    return {
        "net": {"weight": torch.randn(3, 2), "bias": torch.zeros(3)},
        "optimizer": {
            "state": {0: {"step": torch.tensor(5.0), "exp_avg": torch.ones(3, 2)}, 1: {}},
            "param_groups": [{"lr": 3e-4, "betas": (0.9, 0.999), "fused": True, "params": [0, 1]}],
        },
        "rng": torch.arange(10, dtype=torch.uint8),
        "count": 7,
        "name": "sac",
        "nothing": None,
    }


def assert_same(a, b):
    assert type(a) is type(b)
    if isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype
        assert torch.equal(a, b)
    elif isinstance(a, dict):
        assert list(a) == list(b)
        for key in a:
            assert_same(a[key], b[key])
    elif isinstance(a, list | tuple):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    else:
        assert a == b


def test_flatten_unflatten_round_trip_keeps_key_and_container_types():
    state = nested_state()
    tensors, meta = flatten_state(state)
    assert set(tensors) == {
        "net/weight",
        "net/bias",
        "optimizer/state/0/step",
        "optimizer/state/0/exp_avg",
        "rng",
    }
    meta = json.loads(json.dumps(meta))  # it must survive JSON
    assert_same(unflatten_state(tensors, meta), state)


def test_flatten_rejects_what_json_cannot_hold():
    with pytest.raises(TypeError, match="set"):
        flatten_state({"bad": {1, 2}})
    with pytest.raises(TypeError, match="key"):
        flatten_state({"bad": {(1, 2): 3}})


def test_optimizer_state_survives_flatten_save_load(tmp_path):
    param = torch.nn.Parameter(torch.randn(4))
    optimizer = torch.optim.Adam([param], lr=0.1, fused=True)
    for _ in range(3):
        param.grad = torch.randn(4)
        optimizer.step()
    tensors, meta = flatten_state(optimizer.state_dict())
    save_checkpoint(tmp_path, tensors, meta)
    loaded = load_checkpoint(tmp_path)
    assert loaded is not None
    restored = torch.optim.Adam([torch.nn.Parameter(param.detach().clone())], lr=0.5, fused=True)
    restored.load_state_dict(unflatten_state(*loaded))
    assert restored.param_groups[0]["lr"] == 0.1
    assert restored.state_dict()["state"][0]["step"].item() == 3
    assert_same(restored.state_dict()["state"], optimizer.state_dict()["state"])


def test_save_load_round_trip(tmp_path):
    tensors = {"a": torch.randn(2, 3), "b/c": torch.arange(4)}
    metadata = {"learner_step": 12, "config": {"tau": 0.005}}
    path = save_checkpoint(tmp_path / "ckpt", tensors, metadata)
    assert path == tmp_path / "ckpt" / METADATA_FILE
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == [METADATA_FILE, TENSORS_FILE]
    loaded = load_checkpoint(tmp_path / "ckpt")
    assert loaded is not None
    got_tensors, got_metadata = loaded
    assert got_metadata == metadata
    assert_same(dict(sorted(got_tensors.items())), dict(sorted(tensors.items())))


def test_absent_checkpoint_is_none(tmp_path):
    assert load_checkpoint(tmp_path) is None
    assert load_checkpoint(tmp_path / "never-created") is None


def test_tensors_from_another_save_are_detected(tmp_path):
    save_checkpoint(tmp_path / "one", {"x": torch.zeros(3)}, {"step": 1})
    save_checkpoint(tmp_path / "two", {"x": torch.ones(3)}, {"step": 2})
    (tmp_path / "one" / TENSORS_FILE).write_bytes((tmp_path / "two" / TENSORS_FILE).read_bytes())
    with pytest.raises(ConfigError, match="torn"):
        load_checkpoint(tmp_path / "one")


def test_crash_between_the_two_writes_is_detected(tmp_path, monkeypatch):
    save_checkpoint(tmp_path, {"x": torch.zeros(3)}, {"step": 1})
    real_atomic_write = checkpoint.atomic_write

    def crash_on_json(path, write):
        if str(path).endswith(METADATA_FILE):
            raise KeyboardInterrupt  # the process dies before the JSON is renamed into place
        return real_atomic_write(path, write)

    monkeypatch.setattr(checkpoint, "atomic_write", crash_on_json)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(tmp_path, {"x": torch.ones(3)}, {"step": 2})
    monkeypatch.undo()
    with pytest.raises(ConfigError, match="sha256"):
        load_checkpoint(tmp_path)


def test_one_file_of_the_pair_missing_is_detected(tmp_path):
    save_checkpoint(tmp_path / "a", {"x": torch.zeros(3)}, {})
    (tmp_path / "a" / METADATA_FILE).unlink()
    with pytest.raises(ConfigError, match="torn"):
        load_checkpoint(tmp_path / "a")
    save_checkpoint(tmp_path / "b", {"x": torch.zeros(3)}, {})
    (tmp_path / "b" / TENSORS_FILE).unlink()
    with pytest.raises(ConfigError, match="missing"):
        load_checkpoint(tmp_path / "b")


def test_garbled_metadata_is_a_config_error(tmp_path):
    save_checkpoint(tmp_path, {"x": torch.zeros(3)}, {})
    (tmp_path / METADATA_FILE).write_text("{not json")
    with pytest.raises(ConfigError, match="not a modec checkpoint"):
        load_checkpoint(tmp_path)


def test_failed_write_keeps_the_old_file_and_leaves_no_temp_file(tmp_path):
    target = tmp_path / "file.bin"
    checkpoint.atomic_write(target, lambda f: f.write(b"old"))

    def fail_halfway(file):
        file.write(b"new but inc")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        checkpoint.atomic_write(target, fail_halfway)
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["file.bin"]


def test_a_torn_save_falls_back_to_the_previous_checkpoint(tmp_path: Path) -> None:
    save_checkpoint(tmp_path, {"w": torch.zeros(2)}, {"n": 1}, keep_previous=True)
    save_checkpoint(tmp_path, {"w": torch.ones(2)}, {"n": 2}, keep_previous=True)
    assert load_checkpoint(tmp_path)[1] == {"n": 2}
    assert load_checkpoint(tmp_path / "previous")[1] == {"n": 1}
    # killed between the two files of the third save: new tensors, the json of the second
    (tmp_path / TENSORS_FILE).write_bytes(safetensors.torch.save({"w": torch.full((2,), 3.0)}))
    tensors, meta = load_checkpoint(tmp_path)
    assert meta == {"n": 1} and tensors["w"].tolist() == [0.0, 0.0]
    # the torn pair is not kept as previous: the next save keeps the whole one
    save_checkpoint(tmp_path, {"w": torch.full((2,), 4.0)}, {"n": 4}, keep_previous=True)
    assert load_checkpoint(tmp_path / "previous")[1] == {"n": 1}
    assert load_checkpoint(tmp_path)[1] == {"n": 4}
