"""The run's dashboard: which entity paths every process logs, how each is styled, and the Rerun
blueprint that lays them out (docs/design.md, decision 9).

One definition serves three readers: the processes (paths and styles), the blueprint that every
process sends (so the layout applies however the files are opened), and the test that every
view's entities exist in a real recording. One unit per plot; series are named with their unit.

Per actor (a tab named after it): the decision latency stacked by component (encoder, then
+ selection, + adapter, + base = total) with the step's constraint on the same axis and deadline
misses marked where they happen; the raw components; fractions (executed share, rolling miss
rate, episode success); the episode return. Learner, weights and budget each have a tab.
"""

from __future__ import annotations

import uuid
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

from modec.emulation.devices import COMPONENTS

WALL_TIME = "wall_time"
"""The timeline every process logs, beside its step timelines, so every view fills on it."""

MISS_RATE_WINDOW = 100
"""Steps over which an actor's rolling deadline-miss rate is computed."""

Rgba = tuple[int, int, int, int]


def entity(service: str, instance: str, group: str, metric: str) -> str:
    """The one entity-path builder: ``<service>/<instance>/<group>/<metric>``."""
    return f"{service}/{instance}/{group}/{metric}"


@dataclass(frozen=True)
class Style:
    """How one series is drawn: its legend name (with unit), colour, and line or points."""

    name: str
    color: Rgba
    points: bool = False
    width: float = 1.5


@dataclass(frozen=True)
class Plot:
    """One time-series view: a title with its unit, and the entity paths it shows (an exact path,
    or ``<path>/**`` for everything below one: the viewer's query language has no other wildcard)."""

    title: str
    contents: tuple[str, ...]
    image: bool = False  # an image view (its contents are image entities) instead of a time series


@dataclass(frozen=True)
class Tab:
    name: str
    plots: tuple[Plot, ...]
    grid: bool = False


# -------------------------------------------------------------------------------------- actors
COLORS: Mapping[str, Rgba] = {
    "encoder": (148, 103, 189, 255),
    "selection": (255, 127, 14, 255),
    "adapter": (23, 190, 207, 255),
    "base": (31, 119, 180, 255),
    "constraint": (255, 215, 0, 255),
    "miss": (214, 39, 40, 255),
    "executed": (44, 160, 44, 255),
    "miss_rate": (214, 39, 40, 255),
    "success": (31, 119, 180, 255),
    "return": (44, 160, 44, 255),
}


def stack_path(actor_id: str, component: str) -> str:
    """The stacked latency up to and including ``component`` (the base's is the total)."""
    return entity("actor", actor_id, "latency", "total_ms" if component == "base" else f"upto_{component}_ms")


def actor_paths(actor_id: str) -> dict[str, str]:
    """Every per-step or per-episode series of one actor, by metric name."""
    paths = {f"stack_{c}": stack_path(actor_id, c) for c in COMPONENTS}
    paths.update({f"{c}_ms": entity("actor", actor_id, "components", f"{c}_ms") for c in COMPONENTS})
    paths.update(
        constraint_ms=entity("actor", actor_id, "latency", "constraint_ms"),
        deadline_miss=entity("actor", actor_id, "latency", "deadline_miss"),
        executed_fraction=entity("actor", actor_id, "fraction", "executed"),
        miss_rate=entity("actor", actor_id, "fraction", "miss_rate"),
        success=entity("actor", actor_id, "fraction", "success"),
        episode_return=entity("actor", actor_id, "episode", "return"),
        weights_version=entity("actor", actor_id, "weights", "version"),
        weights_apply_delay_ms=entity("actor", actor_id, "weights", "apply_delay_ms"),
    )
    return paths


PALETTE: tuple[Rgba, ...] = (
    (31, 119, 180, 255),
    (255, 127, 14, 255),
    (44, 160, 44, 255),
    (148, 103, 189, 255),
    (23, 190, 207, 255),
    (227, 119, 194, 255),
    (188, 189, 34, 255),
    (140, 86, 75, 255),
)


def actor_color(actor_id: str) -> Rgba:
    """One colour per actor, the same in every process (for plots that show several actors)."""
    return PALETTE[zlib.crc32(actor_id.encode()) % len(PALETTE)]


def actor_styles(actor_id: str) -> dict[str, Style]:
    """Styles of an actor's series, by entity path."""
    paths = actor_paths(actor_id)
    own = actor_color(actor_id)
    styles = {
        paths["stack_encoder"]: Style("encoder (ms)", COLORS["encoder"]),
        paths["stack_selection"]: Style("+ selection (ms)", COLORS["selection"]),
        paths["stack_adapter"]: Style("+ adapter (ms)", COLORS["adapter"]),
        paths["stack_base"]: Style("+ base = total (ms)", COLORS["base"], width=2.0),
        paths["constraint_ms"]: Style("constraint (ms)", COLORS["constraint"], width=1.5),
        paths["deadline_miss"]: Style("deadline miss (at its latency, ms)", COLORS["miss"], points=True, width=1.5),
        paths["executed_fraction"]: Style("executed fraction", COLORS["executed"]),
        paths["miss_rate"]: Style(f"miss rate (last {MISS_RATE_WINDOW} steps)", COLORS["miss_rate"]),
        paths["success"]: Style("episode success (0/1)", COLORS["success"], points=True, width=4.0),
        paths["episode_return"]: Style("episode return", COLORS["return"], points=True, width=4.0),
        paths["weights_version"]: Style(f"{actor_id}: version applied", own, points=True),
        paths["weights_apply_delay_ms"]: Style(f"{actor_id}: publish to apply (ms)", own, points=True),
    }
    styles.update({paths[f"{c}_ms"]: Style(f"{c} (ms)", COLORS[c]) for c in COMPONENTS})
    return styles


def actor_tab(actor_id: str) -> Tab:
    p = actor_paths(actor_id)
    return Tab(
        actor_id,
        (
            Plot(
                f"{actor_id}: decision latency, stacked, and constraint (ms)",
                (*(p[f"stack_{c}"] for c in COMPONENTS), p["constraint_ms"], p["deadline_miss"]),
            ),
            Plot(f"{actor_id}: latency per component (ms)", tuple(p[f"{c}_ms"] for c in COMPONENTS)),
            Plot(
                f"{actor_id}: executed, miss rate, success (fraction)",
                (p["executed_fraction"], p["miss_rate"], p["success"]),
            ),
            Plot(f"{actor_id}: episode return (sum of rewards)", (p["episode_return"],)),
        ),
    )


# -------------------------------------------------------------------------------------- learner
SYSTEM = {
    "updates_per_s": ("update rate (updates/s)", "updates/s"),
    "policy_lag_mean": ("policy lag (versions)", "mean lag (versions)"),
    "replay_size": ("replay and received (transitions)", "replay size"),
    "transitions_received": ("replay and received (transitions)", "received"),
}


def learner_figure_path(schedule: str, group: str, figure: str) -> str:
    return entity("learner", "main", f"{schedule}/{group.replace(' ', '_')}", figure)


def learner_system_path(metric: str) -> str:
    return entity("learner", "main", "system", metric)


LEARNER_WEIGHTS_VERSION = entity("learner", "main", "weights", "version")


def learner_styles(figures: Mapping[str, Mapping[str, tuple[str, str]]]) -> dict[str, Style]:
    """``figures[schedule][figure] = (group, unit)``: what a policy's learner reports."""
    palette = list(COLORS.values())
    styles = {}
    for schedule, named in figures.items():
        for i, (figure, (group, unit)) in enumerate(named.items()):
            styles[learner_figure_path(schedule, group, figure)] = Style(
                f"{schedule} {figure} ({unit})", palette[i % len(palette)]
            )
    for i, (metric, (_, name)) in enumerate(SYSTEM.items()):
        styles[learner_system_path(metric)] = Style(name, palette[i % len(palette)])
    styles[LEARNER_WEIGHTS_VERSION] = Style("learner: version published", COLORS["miss"], width=2.0)
    return styles


def learner_tab(figures: Mapping[str, Mapping[str, tuple[str, str]]]) -> Tab:
    plots: list[Plot] = []
    for schedule, named in figures.items():
        groups: dict[tuple[str, str], list[str]] = {}
        for figure, (group, unit) in named.items():
            groups.setdefault((group, unit), []).append(learner_figure_path(schedule, group, figure))
        plots += [Plot(f"{schedule}: {group} ({unit})", tuple(paths)) for (group, unit), paths in groups.items()]
    by_title: dict[str, list[str]] = {}
    for metric, (title, _) in SYSTEM.items():
        by_title.setdefault(title, []).append(learner_system_path(metric))
    plots += [Plot(title, tuple(paths)) for title, paths in by_title.items()]
    return Tab("learner", tuple(plots), grid=True)


# -------------------------------------------------------------------------------------- weights, budget
BUDGET_SAMPLES = "budget/main/samples"


def budget_samples_path(actor_id: str) -> str:
    return entity("budget", "main", "samples", actor_id)


def weights_tab(actor_ids: Sequence[str]) -> Tab:
    paths = [actor_paths(a) for a in actor_ids]
    return Tab(
        "weights",
        (
            Plot(
                "policy version: published and applied (versions)",
                (LEARNER_WEIGHTS_VERSION, *(p["weights_version"] for p in paths)),
            ),
            Plot("new weights, publish to apply (ms)", tuple(p["weights_apply_delay_ms"] for p in paths)),
        ),
    )


def budget_tab(actor_ids: Sequence[str]) -> Tab:
    return Tab(
        "budget",
        (
            Plot("constraint per actor (ms)", tuple(actor_paths(a)["constraint_ms"] for a in actor_ids)),
            Plot("constraint samples sent per actor (samples)", (f"{BUDGET_SAMPLES}/**",)),
        ),
    )


def layout(actor_ids: Sequence[str], figures: Mapping[str, Mapping[str, tuple[str, str]]]) -> list[Tab]:
    """The whole dashboard: one tab per actor, then learner, weights and budget."""
    return [*(actor_tab(a) for a in actor_ids), learner_tab(figures), weights_tab(actor_ids), budget_tab(actor_ids)]


def encoder_tab(name: str) -> Tab:
    """The tab of one encoder's offline training (``modec encoders train NAME``)."""
    root = f"encoders/{name}"
    return Tab(
        name,
        (
            Plot("validation loss (the model's objective on held-out frames)", (f"{root}/val/val_loss",)),
            Plot("training figures (every 10 steps)", (f"{root}/train/**",)),
            Plot("validation figures (each epoch)", (f"{root}/val/**",)),
            Plot("held-out frames (top) and their reconstructions (bottom)", (f"{root}/reconstructions",), image=True),
        ),
        grid=True,
    )


def blueprint(tabs: Iterable[Tab]):  # -> rerun.blueprint.Blueprint
    """The Rerun blueprint of ``tabs``, on the shared wall-clock timeline."""
    import rerun.blueprint as rrb

    def view(plot: Plot) -> rrb.TimeSeriesView | rrb.Spatial2DView:
        if plot.image:
            return rrb.Spatial2DView(name=plot.title, origin="/", contents=[f"+ /{path}" for path in plot.contents])
        return rrb.TimeSeriesView(
            name=plot.title,
            origin="/",
            contents=[f"+ /{path}" for path in plot.contents],
            plot_legend=rrb.PlotLegend(visible=True),
        )

    containers = []
    for tab in tabs:
        views = [view(p) for p in tab.plots]
        containers.append(rrb.Grid(*views, name=tab.name) if tab.grid else rrb.Vertical(*views, name=tab.name))
    root = rrb.Tabs(*containers, name="modec")
    _stable_ids(root, "modec")
    return rrb.Blueprint(
        root, rrb.TimePanel(timeline=WALL_TIME), collapse_panels=False, auto_views=False, auto_layout=False
    )


def _stable_ids(node, path: str) -> None:
    """Ids from the layout's structure instead of random ones: every process sends the same
    blueprint, byte for byte, so no opening order can show a different one."""
    import rerun.blueprint as rrb

    node.id = uuid.uuid5(uuid.NAMESPACE_URL, f"modec-dashboard/{path}")
    if isinstance(node, rrb.Container):  # a view's contents are its queries, not children
        for i, child in enumerate(node.contents):
            _stable_ids(child, f"{path}/{i}")
