"""Sizes and hyperparameters of seed 001 (continual learning from demonstration with hypernetworks).

Every default cites the table of the seed's Appendix A it comes from. Values the seed does not give are marked
"seed silent" with the source used instead (Auddy et al. 2023b's reference code, github sayantanauddy/clfd-snode,
``tr_hn_lsddm.py`` / ``lsddm_t.py``, which the seed's own experiments build on).

* :func:`preset` gives the experiment 1 & 2 configurations (Table A.1).
* :func:`architecture_preset` gives the experiment 3 configurations (Tables A.2 / A.3), where depth and width of the
  hypernetwork and of the target network vary. Note: at 3 layers Table A.3 gives the sNODE ``f_hat`` of the HN
  [130] x 3 and its ``V`` [70] x 3, while Table A.1 gives [100] x 3 for both; the two presets keep their own table.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

HypernetKind = Literal["hn", "chn"]
TargetKind = Literal["node", "snode"]


@dataclass(frozen=True)
class HypernetConfig:
    """Hypernetwork H(e; Phi) (seed 3.1, 3.1.1)."""

    chunked: bool = False
    task_emb_dim: int = 256  # Table A.1 "Task Emb. dim."
    hidden: tuple[int, ...] = (300, 300, 300)  # Table A.1 "HN hidden layers" [300] x 3 (ReLU, von Oswald et al. 2019)
    chunk_emb_dim: int = 256  # Table A.1 "Chunk Emb. dim." (CHN only)
    chunk_size: int = 8192  # Table A.1 "Chunk dim." (CHN only)
    task_emb_std: float = 1.0  # seed 3.1: e^m drawn from N(0, 1); chunk embeddings likewise (von Oswald et al.)


@dataclass(frozen=True)
class NodeConfig:
    """NODE target f_theta(y) (seed 3.4.1, eq. 3.9-3.10)."""

    state_dim: int = 6  # Table A.1 "NODE output dim." (position + orientation tangent vector)
    hidden: tuple[int, ...] = (150, 150, 150)  # Table A.1 "NODE hidden layers" (HN); CHN: [1000] x 3
    activation: str = "elu"  # Table A.1 "NODE activation"
    time_input: bool = False  # seed 3.4.1: f_theta(y) without time (Auddy et al. 2023a)


@dataclass(frozen=True)
class SNodeConfig:
    """Stable NODE target (seed 3.4.2, eq. 3.11-3.13; Kolter & Manek 2019)."""

    state_dim: int = 6  # Table A.1 "NODE output dim."
    fhat_hidden: tuple[int, ...] = (100, 100, 100)  # Table A.1 "sNODE hidden layers f_hat" (HN); CHN: [1000] x 3
    v_hidden: tuple[int, ...] = (100, 100, 100)  # Table A.1 "sNODE hidden layers V" (HN and CHN)
    fhat_activation: str = "relu"  # seed silent; lsddm_t.py builds f_hat with ReLU
    alpha: float = 0.5  # seed silent (eq. 3.11 alpha); tr_hn_lsddm.py --lsddm_a default
    eps: float = 1e-4  # seed silent; V's eps ||x||^2 term, tr_hn_lsddm.py --lsddm_projfn_eps default
    icnn_rehu: float = 0.01  # seed silent; ReHU width of the ICNN activations, --lsddm_rehu default
    psd_rehu: float = 1.0  # seed silent; ReHU width of the positive-definite wrapper, MakePSD(d=1.0)
    time_input: bool = True  # seed 3.4.2: Auddy et al. 2023b feed the time step to f_hat


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation and continual-learning hyperparameters (seed 3.1 eq. 3.2, 3.2, 3.3, Table A.1)."""

    iterations: int = 40000  # Table A.1 "Train iterations" (per task)
    lr: float = 5e-5  # Table A.1 "Learning rate"; same for Adam, RMSProp and SGD (seed 5.1)
    beta: float = 5e-3  # Table A.1 "beta" (eq. 3.2)
    optimiser: str = "adam"  # seed 5.2: Adam is the best of experiment 1
    initialiser: str = "kaiming"  # seed 4.3.1 / 5.3: Kaiming for experiment 1 and 3
    kaiming_a: float = math.sqrt(5)  # Table A.1 "Kaiming uniform a"
    xavier_gain: float = 1.0  # Table A.1 "Xavier uniform gain" (seed 5.2: sqrt(2) diverged)


@dataclass(frozen=True)
class ClfdConfig:
    """One hypernetwork + target network combination (HN/CHN x NODE/sNODE)."""

    hypernet: HypernetConfig = field(default_factory=HypernetConfig)
    target: NodeConfig | SNodeConfig = field(default_factory=NodeConfig)
    train: TrainConfig = field(default_factory=TrainConfig)


# Table A.1: target hidden widths that differ between HN and CHN (3 layers each).
TABLE_A1_NODE_HIDDEN: dict[HypernetKind, int] = {"hn": 150, "chn": 1000}
TABLE_A1_FHAT_HIDDEN: dict[HypernetKind, int] = {"hn": 100, "chn": 1000}
TABLE_A1_V_HIDDEN: dict[HypernetKind, int] = {"hn": 100, "chn": 100}

# Table A.2 (NODE): layers -> width, for the hypernetwork and for the NODE it generates.
TABLE_A2_HYPERNET: dict[HypernetKind, dict[int, int]] = {
    "hn": {2: 303, 3: 300, 4: 298, 8: 292},
    "chn": {2: 309, 3: 300, 4: 292, 8: 265},
}
TABLE_A2_NODE: dict[HypernetKind, dict[int, int]] = {
    "hn": {2: 211, 3: 150, 4: 123, 8: 81},
    "chn": {2: 1400, 3: 1000, 4: 800, 8: 600},
}

# Table A.3 (sNODE): layers -> width for the hypernetwork and f_hat; V is fixed at [70] x 3 (HN) / [100] x 3 (CHN).
TABLE_A3_HYPERNET: dict[HypernetKind, dict[int, int]] = {
    "hn": {2: 302, 3: 300, 4: 298, 8: 290},
    "chn": {2: 310, 3: 300, 4: 291, 8: 264},
}
TABLE_A3_FHAT: dict[HypernetKind, dict[int, int]] = {
    "hn": {2: 182, 3: 130, 4: 108, 8: 70},
    "chn": {2: 1412, 3: 1000, 4: 817, 8: 535},
}
TABLE_A3_V: dict[HypernetKind, tuple[int, ...]] = {"hn": (70, 70, 70), "chn": (100, 100, 100)}

ARCHITECTURE_LAYERS: tuple[int, ...] = (2, 3, 4, 8)  # seed 4.3.3


def _check_kinds(hypernet: str, target: str) -> None:
    if hypernet not in ("hn", "chn"):
        raise ValueError(f"unknown hypernetwork kind {hypernet!r}; expected 'hn' or 'chn'")
    if target not in ("node", "snode"):
        raise ValueError(f"unknown target kind {target!r}; expected 'node' or 'snode'")


def preset(hypernet: HypernetKind, target: TargetKind, **train: Any) -> ClfdConfig:
    """Experiment 1 & 2 configuration of Table A.1; ``train`` overrides fields of :class:`TrainConfig`."""
    _check_kinds(hypernet, target)
    hcfg = HypernetConfig(chunked=hypernet == "chn")
    tcfg: NodeConfig | SNodeConfig
    if target == "node":
        tcfg = NodeConfig(hidden=(TABLE_A1_NODE_HIDDEN[hypernet],) * 3)
    else:
        tcfg = SNodeConfig(
            fhat_hidden=(TABLE_A1_FHAT_HIDDEN[hypernet],) * 3, v_hidden=(TABLE_A1_V_HIDDEN[hypernet],) * 3
        )
    return ClfdConfig(hypernet=hcfg, target=tcfg, train=TrainConfig(**train))


def architecture_preset(
    hypernet: HypernetKind, target: TargetKind, hypernet_layers: int = 3, target_layers: int = 3, **train: Any
) -> ClfdConfig:
    """Experiment 3 configuration (Table A.2 for NODE, Table A.3 for sNODE); layers in {2, 3, 4, 8}."""
    _check_kinds(hypernet, target)
    for name, layers in (("hypernet_layers", hypernet_layers), ("target_layers", target_layers)):
        if layers not in ARCHITECTURE_LAYERS:
            raise ValueError(f"{name}={layers} is not in Tables A.2/A.3; expected one of {ARCHITECTURE_LAYERS}")
    table_h = TABLE_A2_HYPERNET if target == "node" else TABLE_A3_HYPERNET
    hcfg = HypernetConfig(chunked=hypernet == "chn", hidden=(table_h[hypernet][hypernet_layers],) * hypernet_layers)
    tcfg: NodeConfig | SNodeConfig
    if target == "node":
        tcfg = NodeConfig(hidden=(TABLE_A2_NODE[hypernet][target_layers],) * target_layers)
    else:
        tcfg = SNodeConfig(
            fhat_hidden=(TABLE_A3_FHAT[hypernet][target_layers],) * target_layers, v_hidden=TABLE_A3_V[hypernet]
        )
    return ClfdConfig(hypernet=hcfg, target=tcfg, train=TrainConfig(**train))


# --------------------------------------------------------------------------- run presets (sizes x schedule)


@dataclass(frozen=True)
class RunPreset:
    """How big and how long: a width scale over the seed's tables, and the training schedule and data grid.

    ``width_scale`` multiplies every hidden width (hypernetwork, NODE, f_hat, V) and both embedding sizes, and
    ``width_scale ** 2`` the chunk size, so the CHN still covers its (about width_scale^2 smaller) target in as many
    chunks as at the seed's sizes. ``stride`` subsamples the 1000-step demonstrations (:func:`modec.clfd.data.
    subsample_indices`), ``method`` is the ODE solver, ``lr`` the one learning rate of all three optimisers.
    """

    name: str
    iterations: int
    lr: float
    stride: int
    method: str
    width_scale: float
    description: str


RUN_PRESETS: dict[str, RunPreset] = {
    "seed": RunPreset(
        "seed",
        iterations=40_000,  # Table A.1
        lr=5e-5,  # Table A.1
        stride=1,  # seed 4.1: all 1000 steps
        method="rk4",
        width_scale=1.0,  # Tables A.1-A.3 as written
        description="the seed's sizes and schedule (Tables A.1-A.3); not meant to finish on a CPU",
    ),
    "small": RunPreset(
        "small",
        iterations=200,
        lr=3e-3,  # 200 steps at the seed's 5e-5 leave every optimiser near its initialisation
        stride=100,  # 11 of 1000 steps: 0, 100, ..., 900, 999
        method="euler",  # one field evaluation per interval (RK4 costs 4)
        width_scale=0.2,  # HN [60] x 3, NODE [30] x 3 (HN) / [200] x 3 (CHN), embeddings 51, chunks of 328
        description="sized so the three sweeps (440 runs, 5 seeds each) finish within an hour on 2 CPU cores",
    ),
}


def _scaled(widths: tuple[int, ...], scale: float) -> tuple[int, ...]:
    return tuple(max(4, round(w * scale)) for w in widths)


def scale_config(config: ClfdConfig, scale: float) -> ClfdConfig:
    """``config`` with every hidden width and embedding size x ``scale`` and the chunk size x ``scale ** 2``."""
    if not 0 < scale <= 1:
        raise ValueError(f"width scale must be in (0, 1], got {scale}")
    if scale == 1:
        return config
    h = config.hypernet
    hypernet = replace(
        h,
        task_emb_dim=max(4, round(h.task_emb_dim * scale)),
        hidden=_scaled(h.hidden, scale),
        chunk_emb_dim=max(4, round(h.chunk_emb_dim * scale)),
        chunk_size=max(16, round(h.chunk_size * scale * scale)),
    )
    t = config.target
    target: NodeConfig | SNodeConfig
    if isinstance(t, NodeConfig):
        target = replace(t, hidden=_scaled(t.hidden, scale))
    else:
        target = replace(t, fhat_hidden=_scaled(t.fhat_hidden, scale), v_hidden=_scaled(t.v_hidden, scale))
    return replace(config, hypernet=hypernet, target=target)


def run_config(
    run_preset: str,
    hypernet: HypernetKind,
    target: TargetKind,
    *,
    optimiser: str = "adam",
    initialiser: str = "kaiming",
    hypernet_layers: int | None = None,
    target_layers: int | None = None,
    state_dim: int = 6,
    **train: Any,
) -> ClfdConfig:
    """The configuration of one run: Table A.1 (or Tables A.2/A.3 when layers are given) at a :data:`RUN_PRESETS`
    entry's sizes and schedule; ``train`` overrides further :class:`TrainConfig` fields (e.g. ``iterations``)."""
    if run_preset not in RUN_PRESETS:
        raise ValueError(f"unknown preset {run_preset!r}; expected one of {sorted(RUN_PRESETS)}")
    p = RUN_PRESETS[run_preset]
    schedule: dict[str, object] = {"iterations": p.iterations, "lr": p.lr, "optimiser": optimiser}
    schedule.update(initialiser=initialiser, **train)
    if hypernet_layers is None and target_layers is None:
        base = preset(hypernet, target, **schedule)
    else:
        base = architecture_preset(hypernet, target, hypernet_layers or 3, target_layers or 3, **schedule)
    scaled = scale_config(base, p.width_scale)
    return replace(scaled, target=replace(scaled.target, state_dim=state_dim))


# the config as JSON (checkpoints, the wire): tuples come back as tuples
_TUPLE_FIELDS = ("hidden", "fhat_hidden", "v_hidden")


def config_to_dict(config: ClfdConfig) -> dict[str, Any]:
    """JSON-safe config; the target carries ``kind`` (``"node"`` or ``"snode"``)."""
    d = asdict(config)
    d["target"]["kind"] = "node" if isinstance(config.target, NodeConfig) else "snode"
    return d


def _with_tuples(d: dict[str, Any]) -> dict[str, Any]:
    return {k: tuple(v) if k in _TUPLE_FIELDS else v for k, v in d.items()}


def config_from_dict(d: dict[str, Any]) -> ClfdConfig:
    """Inverse of :func:`config_to_dict`; ValueError for an unknown target kind or field."""
    try:
        target = dict(d["target"])
        kind = target.pop("kind")
        if kind not in ("node", "snode"):
            raise ValueError(f"unknown target kind {kind!r}")
        target_cls = NodeConfig if kind == "node" else SNodeConfig
        return ClfdConfig(
            hypernet=HypernetConfig(**_with_tuples(d["hypernet"])),
            target=target_cls(**_with_tuples(target)),
            train=TrainConfig(**d["train"]),
        )
    except (KeyError, TypeError) as e:
        raise ValueError(f"malformed config: {e!r}") from e
