"""Tests for modec.wire.keys: every key lives under modec/<run_id>/ and the wildcards match them."""

from __future__ import annotations

import pytest

from modec.wire.keys import Keys, actor_id_of, check_chunk
from modec.wire.transport import key_matches

KEYS = Keys("run-2024.06_01")
ACTORS = ("orin-0", "xavier_1", "nano.2", "host-10")


def concrete_keys(keys: Keys = KEYS) -> list[str]:
    out = [keys.weights(), keys.learner_stats()]
    for actor in ACTORS:
        out += [
            keys.budget(actor),
            keys.transitions(actor),
            keys.actor_stats(actor),
            keys.credits(actor),
        ]
    out += [keys.alive("actor", a) for a in ACTORS] + [
        keys.alive("learner", "0"),
        keys.alive("budget", "main"),
    ]
    return out


def test_every_key_is_under_the_run_prefix() -> None:
    assert KEYS.prefix == "modec/run-2024.06_01"
    for key in concrete_keys():
        assert key.startswith("modec/run-2024.06_01/"), key
        assert "*" not in key and "//" not in key and not key.endswith("/")


def test_keys_of_different_runs_do_not_overlap() -> None:
    other = Keys("run-2")
    assert not set(concrete_keys()) & set(concrete_keys(other))
    assert not any(key_matches(KEYS.transitions_all(), k) for k in concrete_keys(other))


def test_concrete_key_layout() -> None:
    assert KEYS.budget("orin-0") == "modec/run-2024.06_01/budget/orin-0"
    assert KEYS.transitions("orin-0") == "modec/run-2024.06_01/actor/orin-0/transitions"
    assert KEYS.actor_stats("orin-0") == "modec/run-2024.06_01/actor/orin-0/stats"
    assert KEYS.weights() == "modec/run-2024.06_01/learner/weights"
    assert KEYS.credits("orin-0") == "modec/run-2024.06_01/learner/credits/orin-0"
    assert KEYS.learner_stats() == "modec/run-2024.06_01/learner/stats"
    assert KEYS.alive("actor", "orin-0") == "modec/run-2024.06_01/alive/actor/orin-0"


@pytest.mark.parametrize(
    ("wildcard", "builder"),
    [
        (KEYS.budget_all(), KEYS.budget),
        (KEYS.transitions_all(), KEYS.transitions),
        (KEYS.actor_stats_all(), KEYS.actor_stats),
    ],
)
def test_wildcards_match_exactly_their_concrete_keys(wildcard: str, builder) -> None:
    mine = {builder(a) for a in ACTORS}
    for key in concrete_keys():
        assert key_matches(wildcard, key) == (key in mine), (wildcard, key)


def test_alive_all_matches_every_presence_key_and_nothing_else() -> None:
    for key in concrete_keys():
        assert key_matches(KEYS.alive_all(), key) == ("/alive/" in key), key


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "orin*", "has space", " lead", "tab\t", "$x", "a?b", "é"])
def test_bad_chunks_raise_value_error(bad: str) -> None:
    with pytest.raises(ValueError, match="actor_id"):
        KEYS.transitions(bad)
    with pytest.raises(ValueError, match="actor_id"):
        KEYS.budget(bad)
    with pytest.raises(ValueError, match="actor_id"):
        KEYS.credits(bad)
    with pytest.raises(ValueError, match="actor_id"):
        KEYS.actor_stats(bad)
    with pytest.raises(ValueError, match="instance"):
        KEYS.alive("actor", bad)
    with pytest.raises(ValueError, match="service"):
        KEYS.alive(bad, "0")
    with pytest.raises(ValueError, match="run_id"):
        Keys(bad)


def test_trailing_newline_is_not_a_valid_chunk() -> None:
    # ``$`` in a Python regex also matches before a final newline
    with pytest.raises(ValueError):
        check_chunk("orin-0\n", "actor_id")


def test_check_chunk_returns_a_good_value() -> None:
    for good in ACTORS:
        assert check_chunk(good, "actor_id") == good


@pytest.mark.parametrize("actor", ACTORS)
def test_actor_id_of(actor: str) -> None:
    assert actor_id_of(KEYS.transitions(actor)) == actor
    assert actor_id_of(KEYS.actor_stats(actor)) == actor
    assert actor_id_of(KEYS.budget(actor)) == actor
    assert actor_id_of(KEYS.credits(actor)) == actor


def test_actor_id_of_a_run_called_actor() -> None:
    keys = Keys("actor")
    assert actor_id_of(keys.transitions("orin-0")) == "orin-0"
    assert actor_id_of(keys.budget("orin-0")) == "orin-0"
