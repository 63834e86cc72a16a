"""modec.reporting.dashboard: the layout, its styles, and a blueprint that is the same in every process."""

from __future__ import annotations

import re

from modec.policies import get_builder
from modec.reporting.dashboard import actor_styles, blueprint, layout, learner_styles

FIGURES = get_builder("static").figures
ACTORS = ["nano-0", "xavier-0", "orin-0"]


def test_one_tab_per_actor_named_after_it_then_learner_weights_budget() -> None:
    tabs = layout(ACTORS, FIGURES)
    assert [t.name for t in tabs] == [*ACTORS, "learner", "weights", "budget"]
    latency = tabs[2].plots[0]
    # the stack, the constraint and the misses share one axis (ms)
    assert latency.contents == (
        "actor/orin-0/latency/upto_encoder_ms",
        "actor/orin-0/latency/upto_selection_ms",
        "actor/orin-0/latency/upto_adapter_ms",
        "actor/orin-0/latency/total_ms",
        "actor/orin-0/latency/constraint_ms",
        "actor/orin-0/latency/deadline_miss",
    )


def test_every_plot_states_one_unit_and_every_series_is_styled_with_it() -> None:
    styles = {**learner_styles(FIGURES)}
    for actor in ACTORS:
        styles.update(actor_styles(actor))
    for tab in layout(ACTORS, FIGURES):
        for plot in tab.plots:
            assert re.search(r"\([^()]+\)$", plot.title), plot.title
            for path in plot.contents:
                if not path.endswith("/**"):
                    assert path in styles, f"{path} has no style"
                    assert styles[path].name, path


def test_the_blueprint_is_identical_whichever_process_builds_it() -> None:
    def structure(tabs) -> list[tuple[str, str, str]]:
        return [(type(n).__name__, str(n.id), str(n.name)) for n in walk(blueprint(tabs).root_container)]

    tabs = layout(ACTORS, FIGURES)
    assert structure(tabs) == structure(layout(ACTORS, FIGURES))  # ids too: no random uuid4
    assert len({node_id for _, node_id, _ in structure(tabs)}) == len(structure(tabs))
    assert structure(tabs) != structure(layout(["orin-0"], FIGURES))


def walk(node):
    import rerun.blueprint as rrb

    yield node
    if isinstance(node, rrb.Container):
        for child in node.contents:
            yield from walk(child)


def test_an_encoders_tab_shows_its_losses_and_reconstructions() -> None:
    import rerun.blueprint as rrb

    from modec.reporting.dashboard import blueprint, encoder_tab

    tab = encoder_tab("vae")
    assert [p.image for p in tab.plots] == [False, False, False, True]
    assert all(c.startswith("encoders/vae/") for p in tab.plots for c in p.contents)
    grid = blueprint([tab]).root_container.contents[0]
    assert isinstance(grid.contents[-1], rrb.Spatial2DView)
