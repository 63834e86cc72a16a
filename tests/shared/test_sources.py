"""modec.sources: one settings model per command, loaded from the command line, the environment,
a TOML file and presets, with the source of every value recorded."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import Field, SecretStr

from modec.errors import ConfigError
from modec.sac.config import SACConfig
from modec.settings import CommandSettings
from modec.sources import BadSettings, Loaded, load, record, to_argv
from services.actor.settings import ActorSettings
from services.budget.settings import BudgetSettings
from services.commands.up import SERVICE_GROUPS, WIRED, Fleet, UpSettings
from services.learner.settings import LearnerSettings


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "run.toml"
    path.write_text(text)
    return path


def test_precedence_is_cli_then_env_then_config_then_preset_then_default(tmp_path: Path) -> None:
    config = write(
        tmp_path,
        'sac-preset = "tiny"\nsteps = 700\n[sac]\nlearning-starts = 300\nreplay-ratio = 0.5\n'
        "[learner]\ncredit-chunk = 99\n",
    )
    environ = {"MODEC_UP_SAC__BATCH_SIZE": "64", "MODEC_UP_SAC__REPLAY_RATIO": "1.0", "HOME": "/nowhere"}
    loaded = load(UpSettings, ["--sac.batch-size", "256", "--config", str(config)], environ=environ)
    s, src = loaded.settings, loaded.sources
    assert s.sac.batch_size == 256 and src["sac.batch_size"] == "cli"  # beats the environment
    assert s.sac.replay_ratio == 1.0 and src["sac.replay_ratio"] == "env:MODEC_UP_SAC__REPLAY_RATIO"
    assert s.sac.learning_starts == 300 and src["sac.learning_starts"] == f"config:{config}"
    assert s.steps == 700 and s.learner.credit_chunk == 99
    tiny = SACConfig.preset("tiny")
    assert s.sac.actor_lr == tiny.actor_lr and src["sac.actor_lr"] == "preset:tiny"
    assert s.seed == 0 and src["seed"] == "default"
    assert src["config"] == "cli" and src["learner.credit_chunk"] == f"config:{config}"


def test_a_config_file_keeps_the_keys_of_mapping_settings(tmp_path: Path) -> None:
    config = write(tmp_path, '[budget-presets]\norin-0 = "orin-10-2"\n[resample_by]\nnano = "episode"\n')
    s = load(UpSettings, ["--config", str(config), "--devices", '["orin", "nano"]'], environ={}).settings
    assert s.budget_presets == {"orin-0": "orin-10-2"} and s.resample_by == {"nano": "episode"}


@pytest.mark.parametrize(
    ("argv", "environ", "config", "message"),
    [
        (["--actor.actor-id", "x"], {}, "", "--actor.actor-id (the command line) is wired by modec up itself"),
        (["--learner.resume"], {}, "", "--learner.resume (the command line) is wired"),
        ([], {"MODEC_UP_ACTOR__DEVICE": "nano"}, "", "--actor.device (the environment) is wired"),
        ([], {}, '[learner]\nzenoh = {mode = "client"}\n', "run.toml) is wired by modec up itself: every process"),
        (["--actor.policy", "static"], {}, "", "set --policy once at the top"),
        ([], {}, "[budget]\nresample = 'episode'\n", "set --resample once at the top"),
        (["--device", "nano"], {}, "", "--device (the command line) is wired by modec up itself: set by --devices"),
    ],
)
def test_settings_modec_up_wires_itself_are_refused_with_a_message(
    tmp_path: Path, argv: list[str], environ: dict[str, str], config: str, message: str
) -> None:
    if config:
        argv = [*argv, "--config", str(write(tmp_path, config))]
    with pytest.raises(ConfigError) as info:
        load(UpSettings, argv, environ=environ)
    assert message in str(info.value)


def test_bad_values_name_the_setting_and_where_it_came_from(tmp_path: Path) -> None:
    with pytest.raises(BadSettings) as info:
        load(UpSettings, [], environ={"MODEC_UP_STEPS": "0"})
    assert info.value.problems[0][0] == "steps" and info.value.problems[0][2] == "env:MODEC_UP_STEPS"
    with pytest.raises(ConfigError, match=r"sac.batch_size = 0: must be >= 1 \(from config:"):
        load(UpSettings, ["--config", str(write(tmp_path, "[sac]\nbatch-size = 0\n"))], environ={})
    with pytest.raises(BadSettings) as info:
        load(UpSettings, ["--restart-backoff-s", "0"], environ={})
    assert info.value.problems[0][0] == "restart_backoff_s"
    with pytest.raises(ConfigError, match="unknown setting 'stepz'"):
        load(UpSettings, ["--config", str(write(tmp_path, "stepz = 1\n"))], environ={})
    with pytest.raises(ConfigError, match="no such file"):
        load(UpSettings, ["--config", str(tmp_path / "missing.toml")], environ={})
    with pytest.raises(ConfigError, match="unrecognized arguments: --stepz"):
        load(UpSettings, ["--stepz", "1"], environ={})


def test_every_setting_of_every_service_can_be_given_to_modec_up() -> None:
    top = set(UpSettings.model_fields)
    for group, child in SERVICE_GROUPS.items():
        own = set(UpSettings.model_fields[group].annotation.model_fields)
        for name in child.model_fields:
            assert name in top or name in own or name in WIRED, f"{group}: {name} cannot be set from modec up"
            assert not (name in top and name in own), f"{group}: {name} is declared twice"


def test_up_hands_each_child_its_settings(tmp_path: Path) -> None:
    argv = [
        "--devices", '["orin", "orin"]', "--sac.batch-size", "64", "--learner.credit-chunk", "256",
        "--actor.transition-batch", "16", "--net.hidden", "32", "--budget.stats-every-s", "5", "--seed", "7",
        "--out", str(tmp_path), "--budget-presets", '{"orin-1": "orin-10-2"}',
    ]  # fmt: skip
    up = load(UpSettings, argv, environ={}).settings
    children = {name: settings for name, _, settings in Fleet(up).plan(["tcp/127.0.0.1:1"] * 6)}
    assert list(children) == ["budget", "learner", "orin-0", "orin-1", "evaluator"]
    learner, budget = children["learner"], children["budget"]
    assert isinstance(learner, LearnerSettings) and isinstance(budget, BudgetSettings)
    assert learner.sac.batch_size == 64 and learner.credit_chunk == 256 and learner.net.hidden == 32
    assert budget.stats_every_s == 5
    assert budget.budget_presets == {"orin-1": "orin-10-2", "evaluator": "orin-12-2"}  # the evaluator's too
    evaluator = children["evaluator"]
    assert evaluator.device == "orin" and not evaluator.flow_control and evaluator.eval.episodes is None  # one per task
    for index, actor_id in enumerate(["orin-0", "orin-1"]):
        actor = children[actor_id]
        assert isinstance(actor, ActorSettings)
        assert (actor.actor_id, actor.actor_index, actor.n_actors, actor.device) == (actor_id, index, 2, "orin")
        assert actor.transition_batch == 16 and actor.net.hidden == 32 and actor.seed == 7
    assert {c.out for c in children.values()} == {tmp_path} and len({c.zenoh.listen[0] for c in children.values()}) == 1


def test_to_argv_rebuilds_the_settings_exactly() -> None:
    actor = ActorSettings(
        actor_id="nano-3",
        device="nano",
        steps=77,
        realtime=True,
        default_constraint_ms=30.5,
        net={"hidden": 32, "head_hidden": [64]},
        zenoh={"mode": "peer", "listen": ["tcp/127.0.0.1:7000"]},
    )
    rebuilt = load(ActorSettings, to_argv(actor), environ={"MODEC_ACTOR_STEPS": "5"}).settings
    assert rebuilt == actor  # every field passed: the child's environment cannot change it
    learner = LearnerSettings(sac_preset="tiny", sac={"batch_size": 9}, resume=False)
    assert load(LearnerSettings, to_argv(learner), environ={}).settings == learner


class WithSecret(CommandSettings):
    password: SecretStr = Field(default=SecretStr("hunter2"), description="a secret")


def test_secrets_never_reach_the_record_or_a_command_line() -> None:
    loaded: Loaded = Loaded(WithSecret())
    assert "hunter2" not in str(record("test", loaded))
    with pytest.raises(ConfigError, match="secret"):
        to_argv(loaded.settings)
