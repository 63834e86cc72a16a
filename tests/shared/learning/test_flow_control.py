"""Tests for modec.learning.flow_control.CreditController: bounded collection, no starvation, no deadlock."""

from __future__ import annotations

import itertools

import pytest

from modec.learning.flow_control import CreditController, TrainingPlan, progress_of
from modec.learning.schedule import Schedule


def controller_of(replay_ratio: float, learning_starts: int, chunk: int) -> CreditController:
    """A controller over one SAC-like schedule."""
    schedule = Schedule("sac", replay_ratio, batch_size=1, learning_starts=learning_starts, columns=())
    return CreditController(TrainingPlan((schedule,)), chunk)


def updates_due(controller: CreditController, received_total: int, buffer_size: int) -> int:
    return controller.plan.due(received_total, buffer_size)["sac"]


def simulate(
    controller: CreditController,
    speeds: dict[str, int],
    target: int,
    learner_rate: int,
    delay: int = 1,
    max_ticks: int = 20_000,
) -> tuple[dict[str, int], int, int]:
    """Actors step up to their grant at ``speeds`` steps a tick; batches reach the learner
    ``delay`` ticks later; the learner does at most ``learner_rate`` of its due updates a tick.

    Asserts the controller's promises on every tick; returns (steps, updates, the tick at which
    the last actor reached its target).
    """
    steps = dict.fromkeys(speeds, 0)
    received = dict.fromkeys(speeds, 0)
    in_flight: list[tuple[int, str, int]] = []  # (arrival tick, actor, steps)
    last_grant = dict.fromkeys(speeds, 0)
    updates, done_tick = 0, -1
    for tick in range(max_ticks):
        # the learner receives what has arrived and does the due updates it has time for
        for item in [x for x in in_flight if x[0] <= tick]:
            in_flight.remove(item)
            received[item[1]] += item[2]
        total = sum(received.values())
        due = updates_due(controller, total, buffer_size=total)
        updates += min(learner_rate, max(0, due - updates))
        active = {a for a in speeds if steps[a] < target}
        if not active and done_tick < 0:
            done_tick = tick
        if not active and not in_flight and updates >= due:
            return steps, updates, done_tick
        changed = controller.grant(received, {"sac": updates}, active)
        assert set(changed) <= active
        for actor, grant in controller.granted.items():
            assert grant >= last_grant[actor], "a grant decreased"
            last_grant[actor] = grant
        if changed:
            committed = sum(received.values()) + sum(max(0, controller.granted.get(a, 0) - received[a]) for a in active)
            assert committed <= controller.allowed_total({"sac": updates}, len(active))
        # actors step up to their grant (and their target)
        for actor in active:
            n = min(
                speeds[actor],
                controller.granted.get(actor, 0) - steps[actor],
                target - steps[actor],
            )
            if n > 0:
                steps[actor] += n
                in_flight.append((tick + delay, actor, n))
        # collected never exceeds what the updates so far justify (plus the headroom)
        assert sum(steps.values()) <= controller.allowed_total({"sac": updates}, len(speeds))
    raise AssertionError(f"deadlock: steps {steps}, updates {updates} after {max_ticks} ticks")


@pytest.mark.parametrize(
    ("replay_ratio", "learning_starts", "chunk"),
    [
        (0.25, 100, 64),
        (1 / 12, 500, 128),
        (1.0, 0, 32),
        (0.5, 3000, 16),
        (2.0, 50, 8),
        # the sac presets' ratios and learning starts with the learner's default chunk of 128
        (1 / 12, 5000, 128),
        (0.25, 1000, 128),
        (0.5, 64, 128),
    ],
)
def test_every_actor_reaches_its_target_at_the_replay_ratio(
    replay_ratio: float, learning_starts: int, chunk: int
) -> None:
    controller = controller_of(replay_ratio=replay_ratio, learning_starts=learning_starts, chunk=chunk)
    speeds = {"orin-0": 50, "xavier-0": 20, "nano-0": 7, "host-0": 100}
    steps, updates, _ = simulate(controller, speeds, target=2000, learner_rate=15, delay=2)
    assert steps == dict.fromkeys(speeds, 2000)
    assert updates / sum(steps.values()) == pytest.approx(replay_ratio, rel=0.01)


def test_a_slow_learner_holds_actors_back() -> None:
    controller = controller_of(replay_ratio=0.5, learning_starts=100, chunk=32)
    speeds = {"a": 1000, "b": 1000}
    # without flow control both would finish on the first tick
    _, _, done_tick = simulate(controller, speeds, target=2000, learner_rate=5)
    # 2000 updates at 5 a tick take 400 ticks; the actors are paced by them
    assert done_tick > 350


def test_chunk_of_one_does_not_deadlock() -> None:
    # the learner settings allow credit_chunk >= 1; with chunk 1, ``left >= chunk // 2`` is
    # ``left >= 0``, true for every actor, so nothing is ever granted
    controller = controller_of(replay_ratio=0.25, learning_starts=10, chunk=1)
    steps, _, _ = simulate(controller, {"a": 5, "b": 3}, target=200, learner_rate=10, max_ticks=5000)
    assert steps == {"a": 200, "b": 200}


@pytest.mark.parametrize(("replay_ratio", "chunk"), [(0.25, 3), (0.1, 4), (1 / 12, 8)])
def test_no_deadlock_when_a_chunk_is_less_than_one_update_worth_of_steps(replay_ratio: float, chunk: int) -> None:
    # Once the learner has done its int(received * ratio) due updates, allowed_total is
    # updates / ratio + chunk, which can be <= received when chunk < 1 / ratio: no update is due
    # until more steps arrive, and no step may be taken until another update is done.
    controller = controller_of(replay_ratio=replay_ratio, learning_starts=10, chunk=chunk)
    steps, _, _ = simulate(controller, {"a": 5}, target=300, learner_rate=10, max_ticks=5000)
    assert steps == {"a": 300}


def test_inactive_actor_gets_nothing() -> None:
    controller = controller_of(replay_ratio=0.25, learning_starts=1000, chunk=64)
    changed = controller.grant({"a": 0, "b": 0}, done={"sac": 0}, active={"a"})
    assert changed == {"a": 64}
    assert "b" not in controller.granted


def test_first_grants_and_headroom() -> None:
    controller = controller_of(replay_ratio=0.25, learning_starts=100, chunk=64)
    # 100 before learning starts plus a chunk per actor (and at most one update's worth of steps)
    allowed = controller.allowed_total({"sac": 0}, n_active=2)
    assert 100 + 128 <= allowed <= 100 + 128 + 4
    assert controller.grant({}, done={"sac": 0}, active={"a", "b"}) == {"a": 64, "b": 64}
    # nothing arrived yet and both still hold a full chunk: no new credit
    assert controller.grant({}, done={"sac": 0}, active={"a", "b"}) == {}
    # "a" used its chunk: 64 received and 64 outstanding on "b" leave room for a chunk
    assert controller.grant({"a": 64}, done={"sac": 0}, active={"a", "b"}) == {"a": 128}
    # "b" used its chunk too: only what is left of ``allowed`` goes to it, not a whole chunk
    left = int(allowed) - 128 - 64
    assert left < 64
    assert controller.grant({"a": 64, "b": 64}, done={"sac": 0}, active={"a", "b"}) == {"b": 64 + left}


def test_no_credit_beyond_what_updates_justify() -> None:
    controller = controller_of(replay_ratio=0.25, learning_starts=0, chunk=100)
    assert controller.grant({}, done={"sac": 0}, active={"a"}) == {"a": 100}
    controller.grant({"a": 100}, done={"sac": 0}, active={"a"})
    assert controller.granted["a"] <= controller.allowed_total({"sac": 0}, n_active=1) < 200
    assert controller.grant({"a": 100}, done={"sac": 25}, active={"a"}) == {"a": 200}


def test_allowed_total_and_updates_due() -> None:
    controller = controller_of(replay_ratio=0.25, learning_starts=1000, chunk=64)
    assert 1000 + 128 <= controller.allowed_total({"sac": 0}, n_active=2) <= 1000 + 128 + 4
    # updates / ratio plus a chunk per active actor (at most one more update's worth on top)
    assert 2000 + 64 <= controller.allowed_total({"sac": 500}, n_active=1) <= 2000 + 64 + 4
    assert controller.allowed_total({"sac": 500}, n_active=3) - controller.allowed_total({"sac": 500}, 1) == 128
    assert updates_due(controller, 999, 999) == 0
    assert updates_due(controller, 1000, 1000) == 250
    assert updates_due(controller, 1003, 1003) == 250


@pytest.mark.parametrize(
    "kwargs",
    [
        {"replay_ratio": 0, "learning_starts": 0, "chunk": 8},
        {"replay_ratio": -0.5, "learning_starts": 0, "chunk": 8},
        {"replay_ratio": 0.25, "learning_starts": 0, "chunk": 0},
    ],
)
def test_bad_arguments_raise(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError):
        controller_of(**kwargs)


def test_a_lost_batch_does_not_stall_the_actor() -> None:
    # the actor took its 128 granted steps, but a 64-step batch never arrived: its reported
    # progress (from its stats) still earns it new credit
    controller = controller_of(replay_ratio=0.25, learning_starts=1000, chunk=128)
    controller.grant({"a": 0}, done={"sac": 0}, active={"a"})
    assert controller.grant({"a": 64}, done={"sac": 0}, active={"a"}, received_total=64) == {"a": 192}
    assert controller.grant({"a": 192}, done={"sac": 0}, active={"a"}, received_total=128) == {"a": 320}


def test_finished_streams_still_count_against_the_replay_ratio() -> None:
    # 900 steps came from an actor that has finished; the one still running may only add what
    # the updates justify on the fleet's total
    controller = controller_of(replay_ratio=0.25, learning_starts=100, chunk=64)
    changed = controller.grant({"b": 0}, done={"sac": 0}, active={"b"}, received_total=900)
    assert changed == {}
    changed = controller.grant({"b": 0}, done={"sac": 225}, active={"b"}, received_total=900)
    assert changed == {"b": 64}


def test_progress_is_what_arrived_or_the_report_never_above_the_grant() -> None:
    assert progress_of(received=64, reported_env_step=128, granted=128) == 128  # a batch lost on the way
    assert progress_of(received=64, reported_env_step=10**9, granted=128) == 128  # a wild report is clamped
    assert progress_of(received=100, reported_env_step=50, granted=128) == 100  # reports lag behind data


def test_the_slowest_schedule_holds_the_fleet_and_a_finished_phase_does_not() -> None:
    fast = Schedule("base", ratio=1 / 12, batch_size=60, learning_starts=100, columns=())
    slow = Schedule("selector", ratio=1 / 300, batch_size=300, learning_starts=300, columns=())
    phase = Schedule("distill", ratio=0.01, batch_size=8, learning_starts=0, columns=(), start_step=0, stop_step=1000)
    plan = TrainingPlan((fast, slow, phase))
    assert plan.learning_starts == 300 and plan.steps_per_update == 300
    assert plan.due(received_total=3000, replay_size=3000) == {"base": 250, "selector": 10, "distill": 10}
    # every schedule up to date through 3000 steps, except the selector at 5 updates (1500 steps)
    assert plan.covered({"base": 250, "selector": 5, "distill": 10}) == 1500
    # the distillation phase ended at step 1000 with its 10 updates: it no longer bounds anything
    assert plan.covered({"base": 250, "selector": 10, "distill": 10}) == 3000
    controller = CreditController(plan, chunk=64)
    assert controller.allowed_total({"base": 250, "selector": 5, "distill": 10}, n_active=1) == 1500 + 64 + 300


def restart_debt_sequence(spread: float) -> list[tuple[int, int, int]]:
    """A learner that restarts from its checkpoint (500 steps granted and covered per actor, ratio
    0.25) while each of two actors took 200 offline steps beyond its grant. After the restart it
    does 1 update per tick, the actors take whatever they are granted. Per tick: (collected,
    updates done, steps still exempt)."""
    controller = controller_of(replay_ratio=0.25, learning_starts=100, chunk=100)
    controller.debt_spread = spread
    controller.granted = {"a": 500, "b": 500}
    received = {"a": 700, "b": 700}  # the offline steps arrive (resent) after the restart
    updates, trace = 250, []  # 250 updates cover 1,000 steps: the 400 offline ones are owed
    for _ in range(800):
        controller.grant(dict(received), {"sac": updates}, {"a", "b"})
        for actor in received:  # the actors take what they were granted
            received[actor] = max(received[actor], controller.granted[actor])
        collected = sum(received.values())
        updates = min(updates + 1, updates_due(controller, collected, collected))
        trace.append((collected, updates, int(controller.exempt)))
    return trace


def longest_wait(trace: list[tuple[int, int, int]]) -> int:
    """The most ticks in a row in which the fleet collected nothing."""
    longest = run = 0
    for before, now in itertools.pairwise(trace):
        run = run + 1 if now[0] == before[0] else 0
        longest = max(longest, run)
    return longest


def test_a_restarts_debt_is_spread_over_the_next_grants() -> None:
    trace = restart_debt_sequence(spread=4.0)
    # the fleet collects on the first tick after the restart: the debt is exempt at first
    assert trace[0][0] == 1400 + 2 * 100 and trace[0][2] == 400
    # the exemption shrinks by one step per 4 collected: gone once about 4 x 400 more have arrived
    gone = next(i for i, (_, _, exempt) in enumerate(trace) if exempt == 0)
    assert abs(trace[gone][0] - (1400 + 4 * 400)) <= 2 * 100
    # the fleet never waits as long as it waits when the debt is charged at once
    assert longest_wait(trace) <= 20 < 40 <= longest_wait(restart_debt_sequence(spread=0.0))
    # and the ratio is paid in full: at the end the updates are as far behind as before the restart
    collected, updates, exempt = trace[-1]
    assert exempt == 0 and collected - updates / 0.25 <= 2 * 100 + 4
    assert CreditController(TrainingPlan((Schedule("s", 0.25, 1, 0, ()),)), 8).debt()["steps"] == 0


def test_without_spreading_the_fleet_waits_until_the_debt_is_paid() -> None:
    trace = restart_debt_sequence(spread=0.0)
    waited = next(i for i, (collected, _, _) in enumerate(trace) if collected > 1400)
    # the 400 offline steps' 100 updates, less the headroom's worth, before the first new credit
    assert waited >= 40
    assert all(exempt == 0 for _, _, exempt in trace)
