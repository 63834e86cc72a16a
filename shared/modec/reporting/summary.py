"""The run's results as files a person can read: summary.json and summary.md (docs/design.md, decision 10)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from modec.files import write_json_atomic


def collect(folder: Path, run_id: str, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Merge the per-process parts under ``folder/parts`` into one summary."""
    parts = folder / "parts"
    actors = [json.loads(p.read_text()) for p in sorted(parts.glob("actor-*.json"))]
    learner, budget, evaluator = (_part(parts / f"{name}-main.json") for name in ("learner", "budget", "evaluator"))
    summary: dict[str, Any] = {
        "run_id": run_id,
        "actors": actors,
        "learner": learner,
        "budget": budget,
    }
    if learner is not None:
        summary["streams"] = streams(actors, learner.get("transitions_received_by_stream", {}))
        summary["transitions_lost"] = sum(s["lost"] for s in summary["streams"])
        audit = learner.get("replay_log", {})
        summary["duplicates"] = audit.get("duplicates_stored")  # rows stored twice, read back from the log
        summary["duplicates_dropped"] = learner.get("duplicates_dropped", 0)  # resends the learner already had
    summary["offline_dropped"] = sum(a.get("offline_dropped", 0) for a in actors)
    # what actors that ended by themselves never got acknowledged (a killed one's outbox died with it,
    # and what of it the learner lacks is in transitions_lost)
    summary["transitions_unacked"] = sum(a.get("transitions_unacked", 0) for a in actors if not a.get("running"))
    summary["startup_s"] = startup_times(actors, learner, budget, evaluator)
    summary.update(extra or {})
    return summary


def _part(path: Path) -> dict[str, Any] | None:
    """A service's summary part, or None where it wrote none."""
    return json.loads(path.read_text()) if path.exists() else None


def startup_times(
    actors: list[dict[str, Any]], learner: dict | None, budget: dict | None, evaluator: dict | None = None
) -> dict[str, Any]:
    """Seconds from each process's creation to its first step (actors) or to serving (learner,
    budget, the in-training evaluator), and the phases on the way: one entry per actor incarnation
    (``nano-0``, ``nano-0.r1``); the others' are their last incarnation's."""
    out: dict[str, Any] = {}
    for a in actors:
        name = a["actor_id"] + (f".r{a['restart']}" if a.get("restart") else "")
        out[name] = a.get("startup")
    out["learner"] = (learner or {}).get("startup")
    out["budget"] = (budget or {}).get("startup")
    out["evaluator"] = (evaluator or {}).get("startup")
    return {k: v for k, v in out.items() if v is not None}


def streams(actors: list[dict[str, Any]], by_stream: dict[str, int]) -> list[dict[str, Any]]:
    """Per actor process (one stream of batches to the learner): what it sent and had acknowledged,
    what the learner holds of its stream, what it dropped itself while the learner was down, and
    what is lost: sent, less dropped, less held.

    A process killed before its first batch (it writes its part when it starts) sent and had
    acknowledged nothing, and the learner has no stream of it: it holds 0 and lost nothing. A
    killed process's last part is at most 2 s old, so what it sent after that is counted nowhere.
    """
    accounts = []
    for a in actors:
        stream = f"{a['actor_id']}/{a['incarnation']}"
        sent, dropped, held = a["transitions_sent"], a.get("offline_dropped", 0), by_stream.get(stream, 0)
        accounts.append(
            {
                "stream": stream,
                "sent": sent,
                "acked": a.get("transitions_acked", 0),
                "held": held,
                "offline_dropped": dropped,
                "lost": max(0, sent - dropped - held),
            }
        )
    return accounts


def markdown(summary: dict[str, Any]) -> str:
    """The summary's figures as Markdown tables."""
    lines = [
        f"# Run {summary['run_id']}",
        "",
        "## Actors",
        "",
        "| actor | device | env steps | sent | misses | miss rate | episodes | success | "
        "latency p50 / p95 / p99 (ms) | full net (ms) | weights applied | budget defaults |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for a in summary["actors"]:
        lat = a["latency_ms"]
        name = a["actor_id"] + (f" (restart {a['restart']})" if a.get("restart") else "")
        name += " (killed)" if a.get("running") else ""
        lines.append(
            f"| {name} | {a['device']} | {a['env_steps']} | {a['transitions_sent']} | "
            f"{a['deadline_misses']} | {a['deadline_miss_rate']:.1%} | {a['episodes']} | {a['success_rate']:.1%} | "
            f"{lat['p50']:.2f} / {lat['p95']:.2f} / {lat['p99']:.2f} | {a['full_network_latency_ms']:.2f} | "
            f"{a['weight_versions_applied']} | {a['budget_default_steps']} |"
        )
    learner = summary.get("learner")
    if learner:
        lines += ["", "## Learner", "", "| figure | value |", "|---|---|"]
        lag, ratio, tl = (
            learner["policy_lag"],
            learner["replay_ratio"],
            learner["transport_latency_ms"],
        )
        rows = [
            (
                "transitions received by the last learner process / in all (resumes and restarts included)",
                f"{learner['transitions_received_session']} / {learner['transitions_received']}",
            ),
            ("transitions rejected", learner["transitions_rejected"]),
            ("transitions lost", summary.get("transitions_lost", "n/a")),
            (
                "duplicates stored / resends dropped",
                f"{summary.get('duplicates')} / {summary.get('duplicates_dropped')}",
            ),
            ("updates", learner["updates"]),
            ("updates/s (update time only)", learner["updates_per_s"]),
            (
                "replay ratio configured / achieved",
                f"{ratio['configured']:.4g} / {ratio['achieved']:.4g}",
            ),
            ("weight versions published", learner["weight_versions_published"]),
            ("policy lag mean / max (versions)", f"{lag['mean']:.2f} / {lag['max']}"),
            ("transition publish-to-receive p50 / p99 (ms)", f"{tl['p50']:.2f} / {tl['p99']:.2f}"),
        ]
        lines += [f"| {k} | {v} |" for k, v in rows]
    startup = {k: v["ready_s"] for k, v in (summary.get("startup_s") or {}).items() if v.get("ready_s") is not None}
    if startup:
        lines += ["", "start-up (s from the process's creation to its first step or to serving): "]
        lines[-1] += ", ".join(f"{name} {s:.1f}" for name, s in startup.items())
    restarts = {name: n for name, n in (summary.get("restarts") or {}).items() if n}
    if restarts or summary.get("chaos"):
        lines += ["", "## Faults", ""]
        lines.append("restarts: " + (", ".join(f"{n} {k}" for n, k in sorted(restarts.items())) or "none"))
        for event in summary.get("chaos") or []:
            back = event.get("recovered_after_s")
            collecting = event.get("collecting_again_after_s")
            stalled = event.get("collection_stalled_max_s")
            lines.append(
                f"- {event['event']} at {event['at_s']} s: "
                + (("serving again after " + f"{back} s") if back is not None else "not seen serving again")
                + (f", the fleet collecting again after {collecting} s" if collecting is not None else "")
                + (f", its longest stall {stalled} s" if stalled is not None else "")
                if event["killed"]
                else f"- {event['event']}: nothing running to kill"
            )
    budget = summary.get("budget")
    if budget:
        presets = ", ".join(f"{a}={p} (per {budget['resample'][a]})" for a, p in sorted(budget["presets"].items()))
        lines += ["", "## Budget", "", f"samples sent: {budget['samples_sent']}; presets: {presets}"]
    return "\n".join(lines) + "\n"


def write(folder: Path, summary: dict[str, Any]) -> None:
    write_json_atomic(folder / "summary.json", summary)
    (folder / "summary.md").write_text(markdown(summary))
