"""The secure profile for multi-host runs, from Zenoh's own features (see docs/security.md).

Every process proves who it is twice: a TLS certificate signed by the run's CA (mutual TLS) and a
user name and password (Zenoh's usrpwd authentication). Both carry the same *identity*:
``learner``, ``budget``, ``actor.<actor_id>`` or ``evaluator.<actor_id>``. The router holds the
user dictionary and an access-control list that gives each identity exactly what its service
does on the wire (:func:`access_control`); everything else is denied.

This module builds the ACL and holds a process's credentials; :func:`modec.wire.transport.zenoh_config`
turns them into Zenoh's configuration. It never logs, prints or serialises a password.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from modec.errors import ConfigError
from modec.wire.keys import Keys, check_chunk

Role = Literal["actor", "evaluator", "learner", "budget"]
Flow = Literal["ingress", "egress"]


def identity(role: Role, actor_id: str | None = None) -> str:
    """The certificate common name and user name of a process: ``learner``, ``actor.orin-0``..."""
    if role in ("learner", "budget"):
        if actor_id is not None:
            raise ValueError(f"the {role} has no actor id (got {actor_id!r})")
        return role
    if actor_id is None:
        raise ValueError(f"an {role} identity needs its actor id")
    return f"{role}.{check_chunk(actor_id, 'actor_id')}"


@dataclass(frozen=True)
class SecureProfile:
    """What one process brings to the secure profile (any part may be absent).

    ``password`` is held in memory only, read from a file at connect time; it is never part of a
    repr, a settings record or a log line. ``users_file`` and ``access_control`` are the router's.
    """

    root_ca: Path | None = None
    cert: Path | None = None
    key: Path | None = None
    user: str | None = None
    password: str | None = field(default=None, repr=False)
    users_file: Path | None = None
    access_control: dict[str, Any] | None = field(default=None, repr=False)

    @property
    def mtls(self) -> bool:
        return self.root_ca is not None and self.cert is not None and self.key is not None


def read_secret(path: Path, setting: str) -> str:
    """The one-line secret in ``path`` (surrounding whitespace dropped); the error never shows it."""
    try:
        secret = Path(path).read_text().strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{setting} = {str(path)!r}: cannot read it ({type(exc).__name__})") from None
    if not secret or "\n" in secret:
        raise ConfigError(f"{setting} = {str(path)!r}: the file must hold the password alone, on one line")
    return secret


def read_acl(path: Path) -> dict[str, Any]:
    """An ``access_control`` block written by ``python -m modec.wire.security acl``."""
    try:
        block = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"zenoh.acl_file = {str(path)!r} is not a readable JSON file: {exc}") from None
    if not isinstance(block, dict) or block.get("enabled") is not True:
        raise ConfigError(f"zenoh.acl_file = {str(path)!r}: not an enabled access_control block; write it anew")
    return block


# ---------------------------------------------------------------------------- the ACL


class _Acl:
    """Rules, subjects and policies of Zenoh's ``access_control`` block, built identity by identity."""

    def __init__(self, prefix: str) -> None:
        self.prefix = prefix
        self.rules: list[dict[str, Any]] = []
        self.subjects: list[dict[str, Any]] = []
        self.policies: list[dict[str, Any]] = []

    def grant(self, who: str, grants: list[tuple[str, list[str], list[Flow], list[str]]]) -> None:
        """Allow ``who`` every (name, messages, flows, key expressions) of ``grants``."""
        ids = []
        for name, messages, flows, key_exprs in grants + _routes(self.prefix):
            ids.append(f"{who}/{name}")
            self.rules.append(
                {"id": ids[-1], "messages": messages, "flows": flows, "permission": "allow", "key_exprs": key_exprs}
            )
        # both proofs must name the identity: a stolen password without the key is worth nothing
        self.subjects.append({"id": who, "cert_common_names": [who], "usernames": [who]})
        self.policies.append({"id": who, "rules": ids, "subjects": [who]})

    def block(self) -> dict[str, Any]:
        return {
            "enabled": True,
            "default_permission": "deny",
            "rules": self.rules,
            "subjects": self.subjects,
            "policies": self.policies,
        }


# What each way of talking needs the router to let through, seen from the client's side of its link
# (ingress: from the client to the router; egress: from the router to the client).
def _routes(prefix: str) -> list[tuple[str, list[str], list[Flow], list[str]]]:
    # Zenoh filters at the writer: a client puts (or queries) only while it knows of a matching
    # subscriber (queryable), so every client must hear the run's declarations, e.g. the learner's
    # actor/*/transitions. A declaration carries no data; what may be sent is ruled at ingress.
    return [("routes", ["declare_subscriber", "declare_queryable"], ["egress"], [f"{prefix}/**"])]


def _send(keys: list[str]) -> list[tuple[str, list[str], list[Flow], list[str]]]:
    return [("send", ["put"], ["ingress"], keys)]


def _receive(keys: list[str]) -> list[tuple[str, list[str], list[Flow], list[str]]]:
    return [("receive", ["declare_subscriber"], ["ingress"], keys), ("receive-data", ["put"], ["egress"], keys)]


def _ask(keys: list[str]) -> list[tuple[str, list[str], list[Flow], list[str]]]:
    return [
        ("ask", ["query"], ["ingress"], keys),
        ("ask-replies", ["reply"], ["egress"], keys),
    ]


def _answer(keys: list[str]) -> list[tuple[str, list[str], list[Flow], list[str]]]:
    return [
        ("answer", ["declare_queryable"], ["ingress"], keys),
        ("answer-queries", ["query"], ["egress"], keys),
        ("answer-replies", ["reply"], ["ingress"], keys),
    ]


def _announce(keys: list[str]) -> list[tuple[str, list[str], list[Flow], list[str]]]:
    return [("announce", ["liveliness_token"], ["ingress"], keys)]


_ANY = "..any.."  # a placeholder chunk the key builders accept, turned into ``*`` afterwards


def _wild(key_exprs: list[str]) -> list[str]:
    return [k.replace(_ANY, "*") for k in key_exprs]


def access_control(run_id: str | None, actors: Sequence[str], evaluators: Sequence[str] = ()) -> dict[str, Any]:
    """The router's ``access_control`` block for a run (``run_id`` None: the same for any run id).

    Only actors publish transitions and stats, each on its own keys; only the learner publishes
    weights, credits, its stats and evaluation requests, and answers weight queries; only the
    budget service answers constraint queries (an actor asks on its own key only); only
    evaluators publish evaluation reports. Each identity announces its own presence only.
    """
    keys = Keys(_ANY if run_id is None else run_id)
    acl = _Acl(keys.prefix)
    for actor_id in actors:
        acl.grant(
            identity("actor", actor_id),
            _send([keys.transitions(actor_id), keys.actor_stats(actor_id)])
            + _receive([keys.weights(), keys.credits(actor_id)])
            + _ask([keys.weights(), keys.budget(actor_id)])
            + _announce([keys.alive("actor", actor_id)]),
        )
    for actor_id in evaluators:
        acl.grant(
            identity("evaluator", actor_id),
            _send([keys.eval_report()])
            + _receive([keys.eval_request()])
            + _ask([keys.weights(), keys.budget(actor_id)])
            + _announce([keys.alive("evaluator", actor_id)]),
        )
    acl.grant(
        identity("learner"),
        _send([keys.weights(), keys.credits(_ANY), keys.learner_stats(), keys.eval_request()])
        + _receive([keys.transitions_all(), keys.actor_stats_all(), keys.eval_report()])
        + _answer([keys.weights()])
        + _announce([keys.alive("learner", "main")]),
    )
    acl.grant(identity("budget"), _answer([keys.budget_all()]) + _announce([keys.alive("budget", "main")]))
    block = acl.block()
    for rule in block["rules"]:
        rule["key_exprs"] = _wild(rule["key_exprs"])
    return block


def main(argv: list[str] | None = None) -> int:
    """``python -m modec.wire.security acl --actors nano-0,orin-0 [--run-id R]``: print the ACL as JSON."""
    parser = argparse.ArgumentParser(prog="python -m modec.wire.security", description=main.__doc__)
    parser.add_argument("what", choices=["acl"])
    parser.add_argument("--run-id", default=None, help="the run's id; none: the same rules for any run id")
    parser.add_argument("--actors", default="", help="comma list of actor ids")
    parser.add_argument("--evaluators", default="", help="comma list of evaluator actor ids")
    args = parser.parse_args(argv)
    ids = [[i for i in text.split(",") if i] for text in (args.actors, args.evaluators)]
    sys.stdout.write(json.dumps(access_control(args.run_id, *ids), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
