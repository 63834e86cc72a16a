"""``modec frames`` and ``modec encoders train NAME | report``: seed 002's offline encoders.

``modec frames`` mines a frame set from Meta-World (:mod:`modec.encoders.frames`);
``modec encoders train NAME`` trains one encoder on it (:mod:`modec.encoders.training`), writing
``<out>/<NAME>.safetensors``, ``<out>/<NAME>.json`` and the Rerun recording
``<out>/<NAME>.rrd``; ``modec encoders report`` tabulates every checkpoint of a folder
(:mod:`modec.encoders.report`).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import ClassVar

from pydantic import Field, field_validator, model_validator
from pydantic_settings import CliPositionalArg, SettingsConfigDict

from modec.encoders.config import EncoderConfig, EncoderName
from modec.reporting.progress import ProgressBar
from modec.runtime import configure_logging
from modec.settings import CommandSettings, TaskSet, _lay_over_preset

log = logging.getLogger("modec.encoders")


class FramesSettings(CommandSettings):
    """Mine frames from Meta-World for the encoders: scripted experts and random play."""

    model_config = SettingsConfigDict(env_prefix="MODEC_FRAMES_")

    out: Path = Field(default=Path("runs/frames"), description="folder the frame set is written to (must be new)")
    frames: int = Field(default=14_235, ge=2, description="frames in all (the seed's 14,235)")
    image_size: int = Field(default=64, ge=16, description="frame side in px: the actors' render size (seed: 128)")
    tasks: TaskSet = Field(default="seed10", description="tasks to play, round-robin over episodes")
    episode_steps: int = Field(default=150, ge=1, le=500, description="steps per episode")
    every: int = Field(default=3, ge=1, description="keep a frame every this many steps")
    expert_share: float = Field(default=2 / 3, ge=0, le=1, description="share of episodes the scripted expert plays")
    expert_noise: float = Field(default=0.3, ge=0, description="std of the Gaussian noise on the expert's actions")
    val_share: float = Field(default=0.3, gt=0, lt=1, description="share of frames held out (whole episodes)")
    seed: int = Field(default=0, ge=0, description="seed of goals, players, noise and the split")
    workers: int = Field(default=2, ge=1, description="mining processes (one renderer each)")
    log_level: str = Field(default="INFO", description="logging level")


class EncoderTrainSettings(CommandSettings):
    """Train one encoder on a frame set; checkpoint as safetensors, losses to Rerun."""

    model_config = SettingsConfigDict(env_prefix="MODEC_ENCODERS_")
    PRESET_GROUPS: ClassVar[dict[str, str]] = {"encoder": "encoder_preset"}

    name: CliPositionalArg[EncoderName] = Field(description="the encoder to train")
    frames: Path = Field(default=Path("runs/frames"), description="frame set folder (written by modec frames)")
    out: Path = Field(default=Path("runs/encoders"), description="folder for NAME.safetensors, NAME.json, NAME.rrd")
    encoder_preset: str = Field(
        default="small", description="encoder preset, the starting point of --encoder.*: small, seed"
    )
    encoder: EncoderConfig = Field(
        default_factory=EncoderConfig, description="encoder settings (defaults: the preset's)"
    )
    seed: int = Field(default=0, ge=0, description="seed of initialisation, minibatches and noise")
    threads: int = Field(default=2, ge=1, description="torch CPU threads")
    max_minutes: float | None = Field(
        default=None, gt=0, description="stop training after this long (saved as it stands)"
    )
    max_steps: int | None = Field(
        default=None, ge=1, description="stop training after this many minibatch steps (saved as it stands)"
    )
    rerun: bool = Field(default=True, description="write the Rerun recording NAME.rrd beside the checkpoint")
    rerun_url: str | None = Field(default=None, description="stream to a Rerun viewer at this URL instead")
    log_level: str = Field(default="INFO", description="logging level")

    @model_validator(mode="before")
    @classmethod
    def _preset_under_overrides(cls, data: object) -> object:
        return _lay_over_preset(data, "encoder", "encoder_preset", EncoderConfig, "small")


class EncoderReportSettings(CommandSettings):
    """Tables 1 and 2 on our frames, reconstructions as PNG, encoder latency per device."""

    model_config = SettingsConfigDict(env_prefix="MODEC_ENCODERS_")

    encoders: Path = Field(default=Path("runs/encoders"), description="folder of checkpoints (modec encoders train)")
    frames: Path = Field(default=Path("runs/frames"), description="frame set whose held-out frames are reconstructed")
    out: Path | None = Field(default=None, description="report folder; none: <encoders>/report")
    log_level: str = Field(default="INFO", description="logging level")


class EncoderCompareSettings(CommandSettings):
    """SAC on raw pixels against SAC on each encoder's latents: modec up per configuration and seed."""

    model_config = SettingsConfigDict(env_prefix="MODEC_ENCODERS_")

    encoders: Path = Field(default=Path("runs/encoders"), description="folder of checkpoints (modec encoders train)")
    names: list[EncoderName] = Field(default=[], description="encoders to compare; empty means every checkpoint found")
    raw: bool = Field(default=True, description="also SAC on raw pixels (the conv networks learned end to end)")
    seeds: int = Field(default=3, ge=1, description="seeds per configuration")
    jobs: int = Field(
        default=1, ge=1, description="runs at once (each run keeps its replay ratio, whatever shares the cores)"
    )
    steps: int = Field(default=6000, ge=1, description="env steps per run (one actor)")
    tasks: TaskSet = Field(default="reach-v3", description="task set of every run")
    device: str = Field(default="orin", description="the one actor's device")
    constraint: str | None = Field(
        default=None,
        description="budget spec of every run's actor and evaluator (e.g. fixed:100: no deadline binds, so runs "
        "differ only in what they learn from); none: modec up's defaults",
    )
    max_episode_steps: int = Field(default=200, ge=1, le=500, description="episode length")
    eval_every: int = Field(default=1000, ge=1, description="env steps between evaluations: the curve's points")
    eval_episodes: int = Field(default=5, ge=1, description="episodes per evaluation")
    up_args: list[str] = Field(
        default=[], description='further options for every modec up, e.g. ["--sac.batch-size", "64"]'
    )
    raw_args: list[str] = Field(
        default=[], description='further options for the raw-pixel runs only, e.g. ["--net.modules", "2"]'
    )
    out: Path = Field(default=Path("runs/encoders-compare"), description="folder for runs/, compare.json, .md, .png")
    log_level: str = Field(default="INFO", description="logging level")

    @field_validator("constraint")
    @classmethod
    def _constraint_is_a_budget_spec(cls, value: str | None) -> str | None:
        if value is not None:
            from modec.emulation.budget import parse_spec

            parse_spec(value)  # a bad spec stops the start with the forms it could have taken
        return value


def run_frames(s: FramesSettings) -> int:
    from modec.encoders.frames import MiningPlan, mine
    from modec.envs import resolve_tasks

    configure_logging(s.log_level)
    plan = MiningPlan(
        tasks=resolve_tasks(s.tasks),
        frames=s.frames,
        image_size=s.image_size,
        episode_steps=s.episode_steps,
        every=s.every,
        expert_share=s.expert_share,
        expert_noise=s.expert_noise,
        val_share=s.val_share,
        seed=s.seed,
    )
    bar = ProgressBar(s.frames, "frames")
    manifest = mine(plan, s.out, workers=s.workers, progress=lambda done, total: bar.update(done))
    bar.close()
    print(
        f"{manifest['frames']} frames ({manifest['splits']['train']} train, {manifest['splits']['val']} val) at "
        f"{manifest['image_size']} px in {len(manifest['shards'])} shards: {s.out}"
    )
    return 0


def run_train(s: EncoderTrainSettings) -> int:
    import torch

    from modec.encoders.frames import FrameSet
    from modec.encoders.training import train_encoder
    from modec.reporting.dashboard import encoder_tab
    from modec.reporting.telemetry import RecordingTelemetry, RerunTelemetry

    configure_logging(s.log_level)
    torch.set_num_threads(s.threads)
    frames = FrameSet.load(s.frames)
    s.out.mkdir(parents=True, exist_ok=True)
    if s.rerun or s.rerun_url:
        telemetry = RerunTelemetry(
            f"encoder-{s.name}-{s.seed}",
            rrd_path=s.out / f"{s.name}.rrd",
            url=s.rerun_url,
            application_id="modec-encoders",  # its own layout: opening it beside a run's files changes neither
        )
        telemetry.send_blueprint([encoder_tab(s.name)])
    else:
        telemetry = RecordingTelemetry()
    bar: ProgressBar | None = None

    def progress(step: int, total: int, note: str) -> None:
        nonlocal bar
        bar = bar or ProgressBar(total, s.name)
        bar.update(step, note)

    try:
        summary = train_encoder(
            s.name,
            s.encoder,
            frames,
            s.out,
            seed=s.seed,
            telemetry=telemetry,
            max_seconds=None if s.max_minutes is None else 60.0 * s.max_minutes,
            max_steps=s.max_steps,
            progress=progress,
        )
    finally:
        if bar is not None:
            bar.close()
        telemetry.close()
    fall = 1.0 - summary["val_loss"] / summary["val_loss_start"]
    print(
        f"{s.name}: {summary['epochs']} epochs in {summary['wall_s']:.0f} s, validation loss "
        f"{summary['val_loss_start']:.4g} -> {summary['val_loss']:.4g} ({fall:.0%} lower); "
        f"{summary['parameters']['total']:,} parameters ({summary['parameters']['on_device']:,} on the device): "
        f"{s.out / (s.name + '.safetensors')}"
    )
    return 0


def run_compare(s: EncoderCompareSettings) -> int:
    import json
    import subprocess
    import sys
    import time
    from concurrent.futures import ThreadPoolExecutor, as_completed

    from modec.encoders.checkpoint import read_metadata
    from modec.encoders.compare import RAW, aggregate, markdown, plot
    from modec.errors import ConfigError
    from modec.files import write_json_atomic
    from services.commands.up import run_finished

    configure_logging(s.log_level)
    found = {p.stem: p for p in sorted(s.encoders.glob("*.safetensors"))}
    names = list(s.names) or list(found)
    missing = [n for n in names if n not in found]
    if missing:
        raise ConfigError(f"no checkpoint for {missing} in {s.encoders} (train them with modec encoders train NAME)")
    sizes = {n: read_metadata(found[n])["image_size"] for n in names}
    if len(set(sizes.values())) > 1:
        raise ConfigError(f"the encoders take frames of different sizes {sizes}: compare encoders of one size")
    image_size = next(iter(sizes.values()), 64)
    configs: dict[str, list[str]] = {RAW: list(s.raw_args)} if s.raw else {}
    configs |= {n: ["--encoder", str(found[n].resolve())] for n in names}
    if not configs:
        raise ConfigError("nothing to compare: give encoders (--names) or keep --raw")
    common = [
        "--steps", str(s.steps), "--devices", s.device, "--tasks", s.tasks, "--obs", "pixels",
        "--net.image-size", str(image_size), "--actor.max-episode-steps", str(s.max_episode_steps),
        "--eval.every", str(s.eval_every), "--eval.episodes", str(s.eval_episodes), "--no-rerun",
        "--offline-steps", "0", *s.up_args,
    ]  # fmt: skip
    if s.constraint is not None:
        common += ["--budget-presets", json.dumps({s.device: s.constraint}), "--eval.constraint", s.constraint]
    runs: dict[str, list[Path]] = {c: [] for c in configs}
    pending: list[tuple[str, int, list[str]]] = []
    for seed in range(s.seeds):  # seed by seed: an interrupted comparison has every configuration's early seeds
        for config, extra in configs.items():
            folder = s.out / "runs" / f"{config}-s{seed}"
            runs[config].append(folder)
            if run_finished(folder):
                log.info("%s seed %d: done before, kept", config, seed)
                continue
            run = ["--seed", str(seed), "--run-id", f"cmp-{config}-s{seed}", "--out", str(folder)]
            argv = ["up", *common, *extra, *run]
            if folder.exists():
                argv.append("--resume")
            pending.append((config, seed, argv))

    def one(job: tuple[str, int, list[str]]) -> tuple[str, int, float]:
        config, seed, argv = job
        log.info("%s seed %d: modec %s", config, seed, " ".join(argv))
        started = time.monotonic()
        result = subprocess.run([sys.executable, "-m", "services.cli", *argv], capture_output=True, text=True)
        if result.returncode != 0:
            tail = result.stderr[-2000:]
            raise ConfigError(f"modec up for {config} seed {seed} failed ({result.returncode}): {tail}")
        return config, seed, time.monotonic() - started

    with ThreadPoolExecutor(max_workers=s.jobs) as pool:  # runs are processes: threads only wait on them
        futures = [pool.submit(one, job) for job in pending]
        try:
            for done, future in enumerate(as_completed(futures), 1):
                config, seed, seconds = future.result()
                log.info("[%d/%d] %s seed %d: %.0f s", done, len(pending), config, seed, seconds)
        except BaseException:
            pool.shutdown(cancel_futures=True)  # a failed run stops the comparison: start no more
            raise
    table = aggregate(runs, s.eval_every)
    s.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(s.out / "compare.json", {"settings": json.loads(s.model_dump_json()), "table": table})
    text = markdown(table, s.steps, s.tasks)
    (s.out / "compare.md").write_text(text)
    seeds = f"{s.seeds} seed{'s' if s.seeds > 1 else ''}"
    plot(table, s.out / "compare.png", f"SAC on {s.tasks}: raw pixels against encoder latents ({seeds})")
    print(text)
    print(f"written: {s.out / 'compare.md'}, compare.json and compare.png")
    return 0


def run_report(s: EncoderReportSettings) -> int:
    from modec.encoders.report import write_report

    configure_logging(s.log_level)
    out = s.out or s.encoders / "report"
    report = write_report(s.encoders, s.frames, out)
    print(report["markdown"])
    print(f"written: {out / 'report.md'}, {out / 'report.json'} and {len(report['pngs'])} PNGs")
    return 0
