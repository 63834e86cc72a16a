"""Seed 001's data (shipped RoboTasks9 / LASA, preprocessing) and continual training, evaluation and checkpoints.

Runs on the real shipped data at tiny sizes: 2 RoboTasks9 tasks, stride 50 (21 steps), 3 demonstrations, hypernetwork
and target hidden (16, 16), 50 iterations per task, HN and CHN x NODE and sNODE. The sNODE runs integrate with Euler
steps (4x cheaper than RK4, whose double backward through grad V dominates the time of this file).
"""

from __future__ import annotations

import fnmatch
import json
import math
import tomllib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

import modec.clfd
from modec.clfd.checkpoint import CHECKPOINT_FORMAT, CheckpointError, load
from modec.clfd.config import ClfdConfig, HypernetConfig, NodeConfig, SNodeConfig, TrainConfig
from modec.clfd.data import (
    Task,
    data_root,
    fit_preprocessing,
    from_states,
    lasa_names,
    lasa_short_names,
    load_lasa,
    load_robottasks9,
    load_tasks,
    normalised_time,
    quaternion_exp,
    quaternion_log,
    quaternion_multiply,
    robottasks9_names,
    subsample_indices,
    to_states,
)
from modec.clfd.metrics import dtw_error
from modec.clfd.results import SPREAD_FACTOR, ClfdResult, demonstration_spread
from modec.clfd.training import rollout, train_continual, train_continual_seeds

REPO = Path(__file__).resolve().parents[3]
TASKS = ("openbox", "bottle2shelf")  # the first two of sequence.txt
STRIDE = 50
DEMOS = (0, 1, 2)
ITERATIONS = 50
COMBOS = [("hn", "node"), ("hn", "snode"), ("chn", "node"), ("chn", "snode")]


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    """One intra-op thread (the machine's cores are shared); module scope so it also covers ``trained``."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def tiny_config(hypernet: str, target: str, iterations: int = ITERATIONS) -> ClfdConfig:
    """Table A.1's structure at toy sizes; chunk size 256 gives the CHN several chunks; lr 1e-3 to learn in 50 steps."""
    h = HypernetConfig(chunked=hypernet == "chn", task_emb_dim=8, hidden=(16, 16), chunk_emb_dim=8, chunk_size=256)
    t = (
        NodeConfig(state_dim=6, hidden=(16, 16))
        if target == "node"
        else SNodeConfig(state_dim=6, fhat_hidden=(16, 16), v_hidden=(16, 16))
    )
    return ClfdConfig(hypernet=h, target=t, train=TrainConfig(iterations=iterations, lr=1e-3))


def tiny_tasks() -> list[Task]:
    return load_robottasks9(TASKS, stride=STRIDE, demos=DEMOS)


@pytest.fixture(scope="module", params=COMBOS, ids=["-".join(c) for c in COMBOS])
def trained(request: pytest.FixtureRequest) -> ClfdResult:
    hypernet, target = request.param
    method = "rk4" if target == "node" else "euler"
    return train_continual(tiny_tasks(), tiny_config(hypernet, target), seed=3, method=method, log_points=5)


# --------------------------------------------------------------------------- package data


def test_package_data_is_found_through_importlib_resources() -> None:
    root = data_root()
    assert Path(str(root)).resolve() == (Path(modec.clfd.__file__).parent / "data").resolve()
    assert not str(Path(str(root)).resolve()).startswith("/work/shared")
    for name in ("LICENSE-clfd-snode", "README.md", "robottasks9/sequence.txt", "lasa/lasa_names.json"):
        assert root.joinpath(*name.split("/")).is_file(), name
    assert (
        "MIT" in root.joinpath("LICENSE-clfd-snode").read_text() and "Auddy" in root.joinpath("README.md").read_text()
    )
    assert robottasks9_names() == [
        p.removesuffix(".npy") for p in (root / "robottasks9" / "sequence.txt").read_text().split()
    ]
    with (root / "robottasks9" / "openbox.npy").open("rb") as f:
        raw = np.load(f)
    assert np.array_equal(load_robottasks9(["openbox"])[0].positions, raw[..., :3])


def test_pyproject_ships_every_data_file() -> None:
    """The wheel's package-data globs match every file under modec/clfd/data (so no data is left behind)."""
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    globs = pyproject["tool"]["setuptools"]["package-data"]["modec.clfd"]
    assert globs == ["data/*", "data/*/*"]
    package = Path(modec.clfd.__file__).parent
    files = [p.relative_to(package).as_posix() for p in (package / "data").rglob("*") if p.is_file()]
    assert len(files) == 2 + 10 + 27  # licence, README; 9 tasks + sequence; 26 shapes + names
    assert all(any(fnmatch.fnmatch(f, g) and f.count("/") == g.count("/") for g in globs) for f in files)


# --------------------------------------------------------------------------- loading


def test_robottasks9_loads_in_sequence_order_with_stride_and_demos() -> None:
    order = robottasks9_names()
    assert order[:2] == list(TASKS) and len(order) == 9
    tasks = load_robottasks9(stride=STRIDE, demos=DEMOS)
    assert [t.name for t in tasks] == order
    t = tasks[0]
    assert t.positions.shape == (3, 21, 3) and t.quaternions is not None and t.quaternions.shape == (3, 21, 4)
    assert t.steps[0] == 0 and t.steps[-1] == 999 and t.state_dim == 6
    assert subsample_indices(1000, 10).size == 101  # the small preset: 1000 steps -> ~100
    full = load_robottasks9(["openbox"])[0]
    assert np.array_equal(t.positions, full.positions[list(DEMOS)][:, t.steps])
    assert np.allclose(np.linalg.norm(t.quaternions, axis=-1), 1.0)


def test_lasa_by_short_or_full_name_default_all_26() -> None:
    names = lasa_names()
    assert len(names) == 26 and names[0] == "Angle" and names[-1] == "Zshape"
    assert [t.name for t in load_lasa(stride=100, demos=[0])] == names
    by_short = load_lasa(["Ang", "Lin"], stride=50)
    by_full = load_lasa(["Angle", "Line"], stride=50)
    assert [t.name for t in by_short] == ["Angle", "Line"]
    assert all(np.array_equal(a.positions, b.positions) for a, b in zip(by_short, by_full, strict=True))
    line = load_lasa(["Line"])[0].positions[0]
    path = np.linalg.norm(np.diff(line, axis=0), axis=1).sum()
    assert path / np.linalg.norm(line[-1] - line[0]) < 1.05  # file task_x11_y11 is the straight "Line"
    assert by_full[0].quaternions is None and by_full[0].state_dim == 2 and lasa_short_names()["Line"] == "Lin"


# --------------------------------------------------------------------------- preprocessing


@pytest.mark.parametrize("dataset,names", [("robottasks9", list(TASKS)), ("lasa", ["Angle", "Sine"])])
def test_preprocessing_round_trip_recovers_raw_data(dataset: str, names: list[str]) -> None:
    for task in load_tasks(dataset, names):
        prep = fit_preprocessing(task)
        states = to_states(task, prep)
        assert states.shape == (task.num_demos, 1000, task.state_dim)
        assert np.abs(states[:, -1]).max() < 1e-12  # goal at the origin
        d = task.positions.shape[2]
        assert np.isclose(np.abs(states[..., :d]).max(), 1.0)  # scale fitted per task
        positions, quaternions = from_states(states, prep)
        assert np.abs(positions - task.positions).max() < 1e-9
        if task.quaternions is not None:
            assert np.isclose(np.abs(states[..., d:]).max(), 1.0)
            assert quaternions is not None and np.abs(quaternions - task.quaternions).max() < 1e-9
        grid = normalised_time(task)
        assert grid[0] == 0.0 and grid[-1] == 1.0 and np.all(np.diff(grid) > 0)


def _rotation(angle: float, axis: np.ndarray) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def test_quaternion_log_map_of_a_known_rotation() -> None:
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    q = _rotation(0.8, axis)
    assert np.allclose(quaternion_log(q), 0.4 * axis, atol=1e-15)  # (angle / 2) * axis
    assert np.allclose(quaternion_exp(quaternion_log(q)), q, atol=1e-15)
    assert np.allclose(quaternion_log(np.array([1.0, 0.0, 0.0, 0.0])), 0.0)
    # a two-step trajectory ending at q_goal: the state is log(q_goal^-1 q_0) / orientation_scale
    goal = _rotation(0.3, np.array([0.0, 0.0, 1.0]))
    q0 = quaternion_multiply(goal, q)
    quats = np.stack([q0, goal])[None]
    task = Task(
        "rot",
        "robottasks9",
        np.array([[[1.0, 0, 0], [0, 0, 0]]]),
        quats,
        np.array([[0.0, 1.0]]),
        np.array([0, 1]),
        (0,),
        1,
    )
    prep = fit_preprocessing(task)
    assert np.isclose(prep.orientation_scale, 0.4 * 2 / 3)  # the largest |component|, 0.4 * 2/3
    assert np.allclose(to_states(task, prep)[0, 0, 3:] * prep.orientation_scale, 0.4 * axis)
    flipped = Task(
        "rot", "robottasks9", task.positions, quats * np.array([[[-1.0], [1.0]]]), task.time, task.steps, (0,), 1
    )
    assert np.allclose(to_states(flipped, prep), to_states(task, prep))  # q and -q: one rotation, one state


# --------------------------------------------------------------------------- bad inputs


def test_bad_names_strides_and_demos_raise() -> None:
    with pytest.raises(ValueError, match="unknown RoboTasks9 task"):
        load_robottasks9(["openbox", "juggling"])
    with pytest.raises(ValueError, match="unknown LASA shape"):
        load_lasa(["Circle"])
    with pytest.raises(ValueError, match="unknown dataset"):
        load_tasks("mnist")
    with pytest.raises(ValueError, match="sequence of task names"):
        load_robottasks9("openbox")
    for stride in (0, 1000, 2.5):
        with pytest.raises(ValueError, match="stride"):
            load_robottasks9(["openbox"], stride=stride)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="out of range"):
        load_robottasks9(["openbox"], demos=[0, 9])
    with pytest.raises(ValueError, match="repeats"):
        load_lasa(["Angle"], demos=[1, 1])


def _fake_robottasks9(root: Path, name: str, payload: bytes | np.ndarray | None) -> Path:
    (root / "robottasks9").mkdir(parents=True)
    (root / "robottasks9" / "sequence.txt").write_text(f"{name}.npy\n")
    path = root / "robottasks9" / f"{name}.npy"
    if isinstance(payload, bytes):
        path.write_bytes(payload)
    elif payload is not None:
        np.save(path, payload)
    return root


def test_bad_files_raise_naming_the_file(tmp_path: Path) -> None:
    good = load_robottasks9(["openbox"])[0]
    cases = {
        "missing": (None, "is missing"),
        "garbage": (b"not an npy file", "not a readable .npy"),
        "shape": (np.zeros((9, 1000, 6)), "must have shape"),
        "nonunit": (np.concatenate([good.positions, 2 * good.quaternions], axis=-1), "non-unit quaternions"),
    }
    for case, (payload, message) in cases.items():
        root = _fake_robottasks9(tmp_path / case, case, payload)
        with pytest.raises(ValueError, match=message) as info:
            load_robottasks9(root=root)
        assert f"{case}.npy" in str(info.value)
    lasa = tmp_path / "lasa_root" / "lasa"
    lasa.mkdir(parents=True)
    (lasa / "lasa_names.json").write_text(json.dumps({"Angle": "Ang"}))
    (lasa / "task_x0_y0.npz").write_bytes(b"PK garbage")
    with pytest.raises(ValueError, match="task_x0_y0.npz is not a readable .npz"):
        load_lasa(root=lasa.parent)


def test_training_rejects_mismatched_inputs() -> None:
    lasa = load_lasa(["Angle"], stride=STRIDE, demos=DEMOS)
    with pytest.raises(ValueError, match="state_dim"):
        train_continual(lasa, tiny_config("hn", "node"))
    with pytest.raises(ValueError, match="same number of demonstrations"):
        tasks = load_robottasks9(["openbox"], stride=STRIDE, demos=DEMOS) + load_robottasks9(["pouring"], stride=50)
        train_continual(tasks, tiny_config("hn", "node"))
    with pytest.raises(ValueError, match="ODE method"):
        train_continual(tiny_tasks(), tiny_config("hn", "node"), method="dopri5")


# --------------------------------------------------------------------------- continual training


def test_error_tensors_have_tasks_by_tasks_by_demos_with_nan_above_diagonal(trained: ClfdResult) -> None:
    for errors in (trained.dtw_errors, trained.quaternion_errors):
        assert errors is not None and errors.shape == (2, 2, 3)
        assert np.all(np.isnan(errors[0, 1]))
        lower = errors[np.tril_indices(2)]
        assert np.all(np.isfinite(lower)) and np.all(lower > 0)
    assert trained.task_names == list(TASKS) and not trained.stopped
    acc = trained.accuracy()
    assert acc.shape == (2, 2) and np.isnan(acc[0, 1]) and np.all(acc[np.tril_indices(2)] >= 0)
    spreads = [demonstration_spread(t) for t in tiny_tasks()]
    assert trained.default_threshold() == pytest.approx(SPREAD_FACTOR * np.array(spreads))
    assert all(s > 0 for s in spreads)
    assert np.all(trained.accuracy(threshold=1e9)[np.tril_indices(2)] == 1.0)
    assert np.all(trained.accuracy(threshold=0.0)[np.tril_indices(2)] == 0.0)
    per_task = trained.accuracy(threshold=[1e9, 0.0])  # one threshold per evaluated task (column)
    assert per_task[0, 0] == 1.0 and per_task[1, 0] == 1.0 and per_task[1, 1] == 0.0
    with pytest.raises(ValueError, match="thresholds must be finite and non-negative"):
        trained.accuracy(threshold=[1.0, -1.0])


def test_seeds_trained_together_follow_their_single_seed_paths() -> None:
    """An ensemble member ends where the same seed trained alone ends (float32 summation order aside)."""
    tasks, config = tiny_tasks(), tiny_config("chn", "snode", iterations=10)
    together = train_continual_seeds(tasks, config, seeds=[5, 3], method="euler")
    alone = train_continual(tasks, config, seed=3, method="euler")
    assert [r.seed for r in together] == [5, 3]
    np.testing.assert_allclose(together[1].dtw_errors, alone.dtw_errors, rtol=1e-3)
    for mine, single in zip(together[1].hnet.parameters(), alone.hnet.parameters(), strict=True):
        torch.testing.assert_close(mine, single, rtol=1e-4, atol=1e-5)
    assert not np.allclose(together[0].dtw_errors[0, 0], together[1].dtw_errors[0, 0])  # seeds differ
    with pytest.raises(ValueError, match="seeds must be distinct"):
        train_continual_seeds(tasks, config, seeds=[1, 1])


def test_errors_are_in_original_units(trained: ClfdResult) -> None:
    """DTW in original units = position scale x DTW of the goal-relative scaled states (translation, isotropy)."""
    for j, task in enumerate(trained.tasks):
        pred = rollout(trained.hnet, trained.target, j, task, trained.method).double().numpy()[..., :3]
        demo = task.states.double().numpy()[..., :3]
        scale = task.preprocessing.position_scale
        expected = [scale * dtw_error(pred[k], demo[k]) for k in range(3)]
        # the states are float32, so the two agree to float32 resolution, not exactly
        assert np.allclose(trained.dtw_errors[1, j], expected, rtol=1e-4)


def test_training_loss_falls_and_logs_a_few_points(trained: ClfdResult) -> None:
    assert [log.iterations for log in trained.logs] == [ITERATIONS, ITERATIONS]
    for log in trained.logs:
        iterations = [p.iteration for p in log.curve]
        assert iterations[0] == 0 and iterations[-1] == ITERATIONS - 1 and 3 <= len(iterations) <= 6
        assert log.curve[-1].trajectory_loss < 0.5 * log.curve[0].trajectory_loss
        assert log.seconds > 0
    assert trained.logs[0].curve[0].regulariser == 0.0  # no earlier task: no regulariser
    assert trained.logs[1].curve[-1].regulariser > 0.0  # Phi moved away from task 1's snapshot


def test_parameter_counts_and_cl_summary(trained: ClfdResult) -> None:
    assert trained.num_params["phi"] == trained.hnet.num_phi()
    assert trained.num_params["target"] == trained.target.num_params
    assert trained.model_sizes == [trained.hnet.num_phi() + 8, trained.hnet.num_phi() + 16]
    row = trained.summary()
    assert set(row) == {"ACC", "REM", "MS", "TE", "FS", "SSS", "CL_sco", "CL_stab"}
    assert 0.99 < row["MS"] < 1.0 and row["SSS"] == 1.0
    out = json.loads(trained.to_json())
    assert out["dtw_errors"][0][1] == [None, None, None] and out["task_names"] == list(TASKS)
    assert out["config"]["target"]["kind"] == ("node" if isinstance(trained.config.target, NodeConfig) else "snode")
    assert len(out["loss_curves"]) == 2 and out["summary"]["ACC"] == row["ACC"]


def test_save_load_round_trip_regenerates_identical_trajectories(trained: ClfdResult, tmp_path: Path) -> None:
    path = trained.save(tmp_path / "run.safetensors")
    ckpt = load(path)
    assert ckpt.config == trained.config and ckpt.task_names == list(TASKS)
    for j, task in enumerate(trained.tasks):
        reloaded = ckpt.load_task(j)
        assert torch.equal(reloaded.states, task.states) and torch.equal(reloaded.time, task.time)
        before = rollout(trained.hnet, trained.target, j, task, trained.method)
        after = rollout(ckpt.hnet, ckpt.target, j, reloaded, trained.method)
        assert torch.equal(before, after)
        assert np.array_equal(ckpt.preprocessing(j).goal_position, task.preprocessing.goal_position)
    positions, quaternions = ckpt.predict(1, trained.method)
    assert positions.shape == (3, 21, 3) and quaternions is not None and quaternions.shape == (3, 21, 4)


def test_checkpoint_errors_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="missing"):
        load(tmp_path / "absent.safetensors")
    damaged = tmp_path / "damaged.safetensors"
    damaged.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json")
    with pytest.raises(CheckpointError, match="damaged"):
        load(damaged)
    other = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(2)}, str(other), metadata={"format": "something/else"})
    with pytest.raises(CheckpointError, match="format 'something/else'"):
        load(other)
    assert issubclass(CheckpointError, ValueError) and CHECKPOINT_FORMAT.startswith("modec.clfd")


def test_checkpoint_tensors_must_match_the_stored_config(tmp_path: Path) -> None:
    result = train_continual(tiny_tasks()[:1], tiny_config("hn", "node", iterations=1))
    path = result.save(tmp_path / "run.safetensors")
    with open(path, "rb") as f:
        header_len = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(header_len))
    meta = header["__metadata__"]
    config = json.loads(meta["config"])
    config["target"]["hidden"] = [32, 32]
    tensors = dict(result.hnet.state_dict())
    save_file(tensors, str(path), metadata={**meta, "config": json.dumps(config)})
    with pytest.raises(CheckpointError, match="do not match its stored config"):
        load(path)


# --------------------------------------------------------------------------- progress and stopping


def test_progress_and_stop_cut_training_short() -> None:
    calls: list[tuple[int, int, str]] = []
    result = train_continual(
        tiny_tasks(),
        tiny_config("hn", "node", iterations=20),
        progress=lambda step, total, note: calls.append((step, total, note)),
        stop=lambda: len(calls) >= 26,  # stop 5 iterations into task 2 (20 + 1 evaluation note + 5)
    )
    steps = [c[0] for c in calls]
    assert all(c[1] == 40 for c in calls) and steps == sorted(steps) and steps[-1] == 25
    assert any("evaluated" in c[2] for c in calls) and "openbox" in calls[0][2]
    assert result.stopped and [log.iterations for log in result.logs] == [20, 5]
    assert result.dtw_errors.shape == (2, 2, 3) and np.all(np.isfinite(result.dtw_errors[1]))
    timed = train_continual(tiny_tasks(), tiny_config("hn", "node", iterations=20), max_seconds=0.0)
    assert timed.stopped and timed.task_names == [] and timed.dtw_errors.shape == (0, 0, 3)
