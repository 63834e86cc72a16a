"""The ``modec`` command line: every command of ``modec --help`` (``up``, the services ``actor``,
``learner``, ``budget``, ``evaluator``, ``eval-actor``, ``router``, and the commands ``eval``,
``bench``, ``fuzz``, ``summarize``, ``view``, ``frames``, ``encoders ...``, ``clfd ...``), each one
:class:`Command`: its settings class and what runs it.

Every option is a settings field (``--help`` shows its one-line doc and its default); every
option can also be given as an environment variable (``MODEC_UP_STEPS=2000``; nested:
``MODEC_UP_SAC__BATCH_SIZE=64``) or in a TOML file (``--config run.toml``). The command line
wins over the environment, which wins over the file, which wins over a preset, which wins over
the default (:mod:`modec.sources`).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from pydantic_settings import BaseSettings

from modec.errors import ConfigError, ModecError
from modec.sources import BadSettings, Loaded, load
from services.actor.evaluator import EvalActorSettings, EvaluatorSettings
from services.actor.settings import ActorSettings
from services.bench.command import BenchSettings
from services.budget.settings import BudgetSettings
from services.clfd.settings import ClfdDemonstratorSettings, ClfdDriverSettings, ClfdLearnerSettings
from services.commands.clfd import ClfdEvalSettings, ClfdSweepSettings, ClfdTrainSettings
from services.commands.clfd_stream import ClfdStreamSettings
from services.commands.encoders import (
    EncoderCompareSettings,
    EncoderReportSettings,
    EncoderTrainSettings,
    FramesSettings,
)
from services.commands.eval import EvalSettings
from services.commands.fuzz import FuzzSettings
from services.commands.router import RouterSettings
from services.commands.study import StudySettings, forward_up_arguments
from services.commands.summarize import SummarizeSettings
from services.commands.up import UpSettings
from services.commands.view import ViewSettings
from services.learner.settings import LearnerSettings


def _up(loaded: Loaded) -> int:
    from services.commands.up import run_up

    return run_up(loaded.settings, loaded.sources)


def _actor(loaded: Loaded) -> int:
    from services.actor.main import run

    return run(loaded)


def _learner(loaded: Loaded) -> int:
    from services.learner.main import run

    return run(loaded)


def _budget(loaded: Loaded) -> int:
    from services.budget.main import run

    return run(loaded)


def _bench(loaded: Loaded) -> int:
    from services.bench.command import run_bench

    return run_bench(loaded.settings)


def _fuzz(loaded: Loaded) -> int:
    from services.commands.fuzz import run_fuzz

    return run_fuzz(loaded.settings)


def _frames(loaded: Loaded) -> int:
    from services.commands.encoders import run_frames

    return run_frames(loaded.settings)


def _encoders_train(loaded: Loaded) -> int:
    from services.commands.encoders import run_train

    return run_train(loaded.settings)


def _encoders_report(loaded: Loaded) -> int:
    from services.commands.encoders import run_report

    return run_report(loaded.settings)


def _encoders_compare(loaded: Loaded) -> int:
    from services.commands.encoders import run_compare

    return run_compare(loaded.settings)


def _clfd_train(loaded: Loaded) -> int:
    from services.commands.clfd import run_train

    return run_train(loaded.settings)


def _clfd_eval(loaded: Loaded) -> int:
    from services.commands.clfd import run_eval

    return run_eval(loaded.settings)


def _clfd_sweep(loaded: Loaded) -> int:
    from services.commands.clfd import run_sweep

    return run_sweep(loaded.settings)


def _eval(loaded: Loaded) -> int:
    from services.commands.eval import run_eval

    return run_eval(loaded.settings)


def _eval_actor(loaded: Loaded) -> int:
    from modec.runtime import run_process
    from services.actor.evaluator import EvalActorService

    return run_process(loaded, "actor", loaded.settings.actor_id, EvalActorService)


def _evaluator(loaded: Loaded) -> int:
    from modec.runtime import run_process
    from services.actor.evaluator import EvaluatorService

    return run_process(loaded, "evaluator", "main", EvaluatorService)


def _clfd_stream(loaded: Loaded) -> int:
    from services.commands.clfd_stream import run_stream

    return run_stream(loaded.settings, dict(loaded.sources))


def _clfd_learner(loaded: Loaded) -> int:
    from services.clfd.learner import run_learner

    return run_learner(loaded)


def _clfd_demonstrator(loaded: Loaded) -> int:
    from services.clfd.demonstrator import run_demonstrator

    return run_demonstrator(loaded)


def _clfd_driver(loaded: Loaded) -> int:
    from services.clfd.driver import run_driver

    return run_driver(loaded)


def _router(loaded: Loaded) -> int:
    from services.commands.router import run_router

    return run_router(loaded.settings)


def _view(loaded: Loaded) -> int:
    from services.commands.view import run_view

    return run_view(loaded.settings)


def _study(loaded: Loaded) -> int:
    from services.commands.study import run_study

    return run_study(loaded.settings)


def _summarize(loaded: Loaded) -> int:
    from services.commands.summarize import run_summarize

    return run_summarize(loaded.settings)


@dataclass(frozen=True)
class Command:
    settings: type[BaseSettings]
    run: Callable[[Loaded], int]
    summary: str
    rewrite: Callable[[Sequence[str]], list[str]] | None = None  # the command line, before it is parsed


COMMANDS: dict[str, Command] = {
    "up": Command(UpSettings, _up, "run everything on this machine (the main job)"),
    "actor": Command(ActorSettings, _actor, "run one actor (one emulated device)"),
    "learner": Command(LearnerSettings, _learner, "run the learner"),
    "budget": Command(BudgetSettings, _budget, "run the budget service"),
    "bench": Command(BenchSettings, _bench, "run the benchmark"),
    "fuzz": Command(FuzzSettings, _fuzz, "send hostile payloads to every service and check each is dropped"),
    "summarize": Command(SummarizeSettings, _summarize, "merge a run folder's parts into its summary"),
    "view": Command(ViewSettings, _view, "open a run's recording in the Rerun viewer"),
    "router": Command(RouterSettings, _router, "run a Zenoh router (scale-out: services join it as clients)"),
    "eval": Command(EvalSettings, _eval, "evaluate trained runs on a grid of devices x constraints x seeds"),
    "study": Command(
        StudySettings,
        _study,
        "train every policy x seed, evaluate each on one grid, compare with intervals over runs",
        forward_up_arguments,
    ),
    "eval-actor": Command(EvalActorSettings, _eval_actor, "one evaluation actor (modec eval starts these)"),
    "evaluator": Command(EvaluatorSettings, _evaluator, "the evaluator of a training run (modec up starts it)"),
    "frames": Command(FramesSettings, _frames, "mine Meta-World frames for the image encoders (seed 002)"),
    "encoders train": Command(EncoderTrainSettings, _encoders_train, "train one image encoder on mined frames"),
    "encoders report": Command(
        EncoderReportSettings, _encoders_report, "tables, reconstructions and latency of encoders"
    ),
    "encoders compare": Command(
        EncoderCompareSettings, _encoders_compare, "SAC on raw pixels against SAC on each encoder's latents"
    ),
    "clfd train": Command(
        ClfdTrainSettings, _clfd_train, "continual learning from demonstration with a hypernetwork (seed 001)"
    ),
    "clfd eval": Command(ClfdEvalSettings, _clfd_eval, "regenerate and score every task of a clfd train folder"),
    "clfd sweep": Command(
        ClfdSweepSettings, _clfd_sweep, "the seed's optimiser, initialiser and architecture sweeps, 5 seeds"
    ),
    "clfd stream": Command(
        ClfdStreamSettings,
        _clfd_stream,
        "expert demonstrations streamed to a continual learner; its generator acts",
    ),
    "clfd learner": Command(ClfdLearnerSettings, _clfd_learner, "the CLfD learner (modec clfd stream starts it)"),
    "clfd demonstrator": Command(
        ClfdDemonstratorSettings, _clfd_demonstrator, "a demonstrator actor (modec clfd stream starts these)"
    ),
    "clfd driver": Command(ClfdDriverSettings, _clfd_driver, "the generator-driven actor (clfd stream starts it)"),
}
GROUPS = {name.split()[0] for name in COMMANDS if " " in name}
"""Commands of two words (``modec encoders train NAME``)."""
SETTINGS = {name: command.settings for name, command in COMMANDS.items()}


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = [
        "usage: modec COMMAND [options]",
        "",
        "modec: deadline-aware robot-control policies, trained by a fleet of emulated embedded devices.",
        "",
        "commands:",
        *(f"  {name:<{width}}  {command.summary}" for name, command in COMMANDS.items()),
        "",
        "'modec COMMAND --help' lists the command's options.",
    ]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``modec`` console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(usage())
        return 0
    words = 2 if args[0] in GROUPS and len(args) > 1 else 1
    name = " ".join(args[:words])
    command = COMMANDS.get(name)
    if command is None:
        print(f"modec: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    try:
        argv = command.rewrite(args[words:]) if command.rewrite else args[words:]
        loaded = load(command.settings, argv, prog=f"modec {name}")
        return command.run(loaded)
    except BadSettings as exc:
        for path, message, source in exc.problems:
            print(f"modec: bad setting {path!r}: {message} (from {source})", file=sys.stderr)
        return 2
    except ConfigError as exc:
        print(f"modec: {exc}", file=sys.stderr)
        return 2
    except ModecError as exc:
        print(f"modec: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
