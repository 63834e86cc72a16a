"""The ``modec`` command line: ``up``, ``actor``, ``learner``, ``budget`` and ``bench``.

Every option is a settings field (``--help`` shows its one-line doc); every option can also be
given as an environment variable (``MODEC_ACTOR_STEPS=100``; nested: ``MODEC_ACTOR_ZENOH__MODE``).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from pydantic import Field, ValidationError
from pydantic_settings import BaseSettings, CliApp, CliSubCommand, SettingsConfigDict

from modec.errors import ConfigError, ModecError
from services.actor.settings import ActorSettings
from services.bench import BenchSettings
from services.budget.settings import BudgetSettings
from services.learner.settings import LearnerSettings
from services.up import SummarizeSettings, UpSettings


class UpCommand(UpSettings):
    """Run the whole system on this machine: budget, learner and one actor per device."""

    def cli_cmd(self) -> None:
        from services.up import run_up

        raise SystemExit(run_up(self))


class ActorCommand(ActorSettings):
    """Run one actor (one emulated device)."""

    def cli_cmd(self) -> None:
        from services.actor.main import run

        raise SystemExit(run(self))


class LearnerCommand(LearnerSettings):
    """Run the learner (SAC over every actor's transitions)."""

    def cli_cmd(self) -> None:
        from services.learner.main import run

        raise SystemExit(run(self))


class BudgetCommand(BudgetSettings):
    """Run the budget service (inference-time constraints per actor)."""

    def cli_cmd(self) -> None:
        from services.budget.main import run

        raise SystemExit(run(self))


class BenchCommand(BenchSettings):
    """Benchmark: env steps/s, fleet steps/s, transport latency, weight sync, SAC updates/s."""

    def cli_cmd(self) -> None:
        from services.bench import run_bench

        raise SystemExit(run_bench(self))


class SummarizeCommand(SummarizeSettings):
    """Merge a run folder's per-process parts into summary.json and summary.md."""

    def cli_cmd(self) -> None:
        from services.up import run_summarize

        raise SystemExit(run_summarize(self))


class Modec(BaseSettings):
    """modec: deadline-aware robot-control policies, trained by a fleet of emulated embedded devices."""

    model_config = SettingsConfigDict(
        cli_prog_name="modec",
        cli_kebab_case=True,
        cli_implicit_flags=True,
        cli_use_class_docs_for_groups=True,
    )

    up: CliSubCommand[UpCommand] = Field(description="run everything on this machine (the main job)")
    actor: CliSubCommand[ActorCommand] = Field(description="run one actor")
    learner: CliSubCommand[LearnerCommand] = Field(description="run the learner")
    budget: CliSubCommand[BudgetCommand] = Field(description="run the budget service")
    bench: CliSubCommand[BenchCommand] = Field(description="run the benchmark")
    summarize: CliSubCommand[SummarizeCommand] = Field(description="merge a run folder's parts into its summary")

    def cli_cmd(self) -> None:
        CliApp.run_subcommand(self)


COMMANDS = ("up", "actor", "learner", "budget", "bench", "summarize")
SETTINGS = {
    "up": UpSettings,
    "actor": ActorSettings,
    "learner": LearnerSettings,
    "budget": BudgetSettings,
    "bench": BenchSettings,
    "summarize": SummarizeSettings,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``modec`` console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args:
        args = ["--help"]
    try:
        CliApp.run(Modec, cli_args=args)
    except ValidationError as exc:
        if exc.title != Modec.__name__:
            raise  # not a setting: a bug, keep its traceback
        for error in exc.errors():
            where = ".".join(str(p) for p in error["loc"][1:]) or str(error["loc"][0])
            print(
                f"modec: bad setting {where!r}: {error['msg']} (got {error.get('input')!r})",
                file=sys.stderr,
            )
        return 2
    except ConfigError as exc:
        print(f"modec: {exc}", file=sys.stderr)
        return 2
    except ModecError as exc:
        print(f"modec: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
