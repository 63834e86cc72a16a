"""Weights between learner and actors: safetensors bytes, and the rule that orders versions.

Versions increase within one learner process; a later-started learner outranks every earlier one
(its version 0 included), so a late message from a replaced learner is never applied. The actor
side (:class:`WeightsApplier`) applies only weights newer than what it runs, counts the ones it
cannot use, and stops with a message if the very first weights do not fit its network.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable

import numpy as np
import safetensors
import safetensors.torch
import torch
from torch import nn

from modec.errors import ConfigError
from modec.wire.models import Weights

log = logging.getLogger(__name__)

MAX_CLOCK_SKEW_S = 300.0  # how far ahead of this host's clock another host's may be

Order = tuple[float, int]
NONE: Order = (float("-inf"), -1)


def order(weights: Weights) -> Order:
    """Weights compare by (learner started at, version)."""
    return (weights.learner_started_at, weights.version)


class WeightsMismatch(ValueError):
    """Valid weights for another network: keys, shapes or dtypes differ from the actor's."""


WIRE_DTYPES = ("float32", "float16")
"""How floating parameters may travel: as they are, or in half precision (half the bytes)."""


def policy_state_bytes(actor: nn.Module, wire: str = "float32") -> bytes:
    """The actor's weights as safetensors bytes: what the learner publishes to actors.

    ``wire="float16"`` sends float32 parameters in half precision (the learner keeps float32;
    :func:`load_policy_state` widens them again). Buffers always travel as they are, and so does
    a parameter that half precision cannot hold (a value beyond 65504 would become infinite).
    """
    if wire not in WIRE_DTYPES:
        raise ValueError(f"weights wire dtype {wire!r}: choose one of {WIRE_DTYPES}")
    parameters = {name for name, _ in actor.named_parameters()}
    tensors = {}
    for name, value in actor.state_dict().items():
        value = value.detach()
        if wire == "float16" and name in parameters and value.dtype == torch.float32:
            half = value.to(torch.float16)
            value = half if _sane(half, parameter=True) else value  # beyond float16's range: as it is
        tensors[name] = value.contiguous()
    return safetensors.torch.save(tensors)


def _sane(tensor: torch.Tensor, parameter: bool) -> bool:
    """No NaN anywhere; no infinity in a parameter (a buffer may hold one: an unbounded latency).

    Checked in numpy: on this CPU ``torch.isfinite(t).all()`` over the static network's 24
    tensors took 2.5 ms of an actor's 3.5 ms weights load, numpy's 0.28 ms (issue 9)."""
    values = (tensor.float() if tensor.dtype == torch.bfloat16 else tensor).numpy()
    return bool(np.isfinite(values).all()) if parameter else not bool(np.isnan(values).any())


def load_policy_state(actor: nn.Module, data: bytes) -> None:
    """Load ``policy_state_bytes`` output into ``actor``; never unpickles. A float32 parameter
    may arrive in half precision (``wire="float16"``): it is widened as it is copied in.

    Raises ValueError naming the first key, shape or dtype that does not match ``actor``.
    """
    try:
        loaded = safetensors.torch.load(data)
    except safetensors.SafetensorError as error:
        raise ValueError(f"policy weights are not valid safetensors: {error}") from error
    expected = actor.state_dict()
    parameters = {name for name, _ in actor.named_parameters()}
    for name, tensor in expected.items():
        if name not in loaded:
            raise WeightsMismatch(f"policy weights lack {name!r}")
        got = loaded[name]
        widened = got.dtype == torch.float16 and tensor.dtype == torch.float32 and name in parameters
        if got.shape != tensor.shape or (got.dtype != tensor.dtype and not widened):
            raise WeightsMismatch(
                f"policy weight {name!r} is {got.dtype}{list(got.shape)}, "
                f"the actor needs {tensor.dtype}{list(tensor.shape)}"
            )
        if got.is_floating_point() and not _sane(got, parameter=name in parameters):
            raise ValueError(f"policy weight {name!r} holds {'NaN or infinity' if name in parameters else 'NaN'}")
    unexpected = sorted(name for name in loaded if name not in expected)
    if unexpected:
        raise WeightsMismatch(f"policy weights have {unexpected[0]!r}, which the actor does not")
    actor.load_state_dict(loaded)


class WeightsApplier:
    """Loads into ``network`` only weights newer than those it holds."""

    def __init__(self, network: nn.Module) -> None:
        self.network = network
        self.order: Order = NONE
        self.applied = 0
        self.rejected = 0
        self.superseded = 0  # valid, but a newer version arrived with them

    @property
    def version(self) -> int:
        """Version of the weights loaded now; -1 before the first."""
        return self.order[1]

    def offer(self, received: Iterable[Weights | None]) -> Weights | None:
        """Apply the newest of ``received`` that is newer than ours and loads (None entries:
        undecodable, counted as rejected); a burst's older ones are superseded. Weights that do not
        load (NaN, another network) are counted and the next newest is tried: a broken message
        does not hide a valid version that came with it. Returns the weights applied, if any."""
        candidates = list(received)
        self.rejected += candidates.count(None)
        valid = [w for w in candidates if w is not None and not self._from_the_future(w)]
        valid.sort(key=order, reverse=True)  # newest first (stable: of equal ones, the first that came)
        for i, weights in enumerate(valid):
            if order(weights) <= self.order:  # late or replayed messages: what runs is as new
                for late in valid[i:]:
                    self.superseded += 1
                    log.info(
                        "dropped weights version %d: not newer than the version %d running", late.version, self.version
                    )
                return None
            if self.load(weights):
                for older in valid[i + 1 :]:  # a burst: only the newest is worth loading
                    self.superseded += 1
                    log.info("dropped weights version %d: version %d came with it", older.version, weights.version)
                return weights
        return None

    def _from_the_future(self, weights: Weights) -> bool:
        """A learner cannot have started later than now: such weights would outrank every real
        version for ever (counted and dropped)."""
        if weights.learner_started_at <= time.time() + MAX_CLOCK_SKEW_S:
            return False
        self.rejected += 1
        log.warning(
            "dropped weights version %d: its learner started at %.0f, in the future",
            weights.version,
            weights.learner_started_at,
        )
        return True

    def load(self, weights: Weights, first: bool = False) -> bool:
        """Load ``weights``; False (counted) if they do not fit. On the ``first`` load, weights of
        another network raise ConfigError: no later version would fit either."""
        if first and self._from_the_future(weights):  # (offer filters them out before)
            return False
        try:
            load_policy_state(self.network, weights.tensors)
        except ValueError as exc:
            if first and isinstance(exc, WeightsMismatch):
                raise ConfigError(
                    f"the learner's weights do not fit this actor's network ({exc}); the actor and the "
                    "learner must use the same --tasks, --policy and --net"
                ) from exc
            self.rejected += 1
            log.warning("dropped weights version %d: %s", weights.version, exc)
            return False
        self.order = order(weights)
        self.applied += 1
        return True
