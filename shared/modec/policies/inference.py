"""The acting forward pass at batch 1, in numpy, on views of the torch network's parameters.

An actor decides one observation at a time. At batch 1 torch spends most of a forward pass
dispatching its ~60 small ops (0.7 ms for the soft-modular network on this CPU); numpy's
matrix-vector products on the same float32 weights take a fraction of that. The arrays here
are views of the parameters (no copies): ``load_state_dict`` copies new weights into those
same tensors in place, so a weights update is seen at once. Code that replaces a parameter
instead (``.to()``, a new ``nn.Parameter``) must call :meth:`SoftModularForward.bind` again.

The torch forward stays the reference: the tests hold the two to 1e-4 on random weights, for
the full network and for masked ones.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from modec.policies.networks import LOG_STD_MAX, LOG_STD_MIN, SoftModularActor
from modec.sac.learning import sample_action


def _silu(x: np.ndarray) -> np.ndarray:
    return x * (0.5 + 0.5 * np.tanh(0.5 * x))  # x * sigmoid(x), with no overflow at large -x


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    e /= e.sum(axis=-1, keepdims=True)
    return e


def _view(tensor: torch.Tensor) -> np.ndarray:
    return tensor.detach().numpy()


class SoftModularForward:
    """``forward(obs, mask) -> (mean, log_std)`` of a :class:`SoftModularActor`, for one ``obs``.

    ``obs`` is float32 (obs_dim,); ``mask`` is None (every module) or a bool (L, M) array.
    Returns float32 arrays of shape (action_dim,), the same values as
    ``network(obs[None], mask)`` up to float rounding.
    """

    def __init__(self, network: SoftModularActor) -> None:
        self.network = network
        self.config = network.config
        self.bind()

    def bind(self) -> None:
        """(Re)make the views of the network's parameters."""
        n = self.network
        linear = lambda m: (_view(m.weight).T, _view(m.bias))  # noqa: E731 - (in, out) for x @ w
        self.state_encoder = linear(n.state_encoder)
        self.task_encoder = linear(n.task_encoder)
        self.routing = [linear(n.routing_trunk[0]), linear(n.routing[0]), linear(n.routing[2])]
        self.module_weight = [_view(w) for w in n.module_weight]  # (M, in, out)
        self.module_bias = [_view(b) for b in n.module_bias]  # (M, out)
        self.head = [linear(m) for m in n.head if isinstance(m, torch.nn.Linear)]

    def __call__(self, obs: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        w, b = self.state_encoder
        d = self.network.state_dim
        state = _silu(obs[:d] @ w + b)
        w, b = self.task_encoder
        task = _silu(obs[d:] @ w + b)
        (w0, b0), (w1, b1), (w2, b2) = self.routing
        trunk = _silu(state @ w0 + b0) * task
        logits = _silu(trunk @ w1 + b1) @ w2 + b2
        m = cfg.modules
        between = logits[:-m].reshape(cfg.layers - 1, m, m)
        final = logits[-m:]
        if mask is None:
            out = _silu(np.matmul(state, self.module_weight[0]) + self.module_bias[0])  # (M, d)
            for layer in range(1, cfg.layers):
                mixed = _softmax(between[layer - 1]) @ out  # (M, h): what each destination reads
                weight, bias = self.module_weight[layer], self.module_bias[layer]
                out = _silu(np.matmul(mixed[:, None, :], weight)[:, 0] + bias)
            features = _softmax(final) @ out
        else:
            features = self._masked(state, between, final, np.asarray(mask, dtype=bool))
        for w, b in self.head[:-1]:
            features = _silu(features @ w + b)
        w, b = self.head[-1]
        out = features @ w + b
        half = len(out) // 2
        mean, log_std = out[:half], out[half:]
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (np.tanh(log_std) + 1.0)
        return mean, log_std

    def _masked(self, state: np.ndarray, between: np.ndarray, final: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Only the selected modules, one matrix-vector product each (no gathered weight copies)."""
        if not mask.any(axis=-1).all():
            raise ValueError("every modular layer needs at least one selected module")
        active = np.flatnonzero(mask[0])
        weight, bias = self.module_weight[0], self.module_bias[0]
        out = np.stack([_silu(state @ weight[j] + bias[j]) for j in active])
        for layer in range(1, self.config.layers):
            nxt = np.flatnonzero(mask[layer])
            mixed = _softmax(between[layer - 1][np.ix_(nxt, active)]) @ out
            weight, bias = self.module_weight[layer], self.module_bias[layer]
            out = np.stack([_silu(mixed[i] @ weight[j] + bias[j]) for i, j in enumerate(nxt)])
            active = nxt
        return _softmax(final[active]) @ out


def tanh_gaussian_action(
    mean: np.ndarray, log_std: np.ndarray, rng: np.random.Generator, deterministic: bool = False
) -> np.ndarray:
    """``tanh(mean + std * noise)`` (or ``tanh(mean)``), float32: the acting half of
    :func:`modec.sac.learning.sample_action`, without the log-probability nobody reads there."""
    if deterministic:
        return np.tanh(mean).astype(np.float32, copy=False)
    noise = rng.standard_normal(mean.shape, dtype=np.float32)
    return np.tanh(mean + np.exp(log_std) * noise).astype(np.float32, copy=False)


def draw_action(
    network: torch.nn.Module,
    forward: SoftModularForward | None,
    obs: np.ndarray,
    rng: np.random.Generator,
    deterministic: bool = False,
    mask: torch.Tensor | None = None,
) -> np.ndarray:
    """The action for one ``obs`` from an acting network ``(obs, mask) -> (mean, log_std)``:
    through ``forward`` (numpy, noise from ``rng``) where there is one, else through torch
    (pixel networks; noise from torch's generator). ``mask``: the bool (L, M) modules to run."""
    if forward is not None:
        return tanh_gaussian_action(*forward(obs, None if mask is None else mask.numpy()), rng, deterministic)
    with torch.inference_mode():
        extra = () if mask is None else (mask,)
        mean, log_std = network(torch.from_numpy(obs).unsqueeze(0), *extra)
        action = torch.tanh(mean) if deterministic else sample_action(mean, log_std)[0]
    return action.squeeze(0).numpy()


def actions_by_option(
    network: Callable[[torch.Tensor, int], tuple[torch.Tensor, torch.Tensor]],
    obs: torch.Tensor,
    options: list[int],
    deterministic: bool = False,
) -> np.ndarray:
    """Each row's action from a network that runs one option (a width, a depth) for a whole
    batch, ``network(obs, option) -> (mean, log_std)``: one forward per option any row chose, on
    those rows. ``deterministic``: the mean action, else a draw from torch's generator (float32,
    (B, action_dim))."""
    actions: np.ndarray | None = None
    for option in sorted(set(options)):
        rows = [i for i, o in enumerate(options) if o == option]
        mean, log_std = network(obs[rows], option)
        picked = torch.tanh(mean) if deterministic else sample_action(mean, log_std)[0]
        if actions is None:
            actions = np.empty((len(options), picked.shape[1]), dtype=np.float32)
        actions[rows] = picked.numpy()
    assert actions is not None  # at least one row
    return actions


def draw_actions(
    network: torch.nn.Module,
    obs: np.ndarray,
    rng: np.random.Generator,
    deterministic: bool = False,
    masks: torch.Tensor | None = None,
) -> np.ndarray:
    """:func:`draw_action` for a batch: (B, obs_dim) -> float32 (B, action_dim), one torch
    forward for every row (at a batch of ten it costs about what one row does), the noise drawn
    from ``rng`` for all rows at once. ``masks``: each row's bool (L, M) modules, (B, L, M)."""
    with torch.inference_mode():
        extra = () if masks is None else (masks,)
        mean, log_std = network(torch.from_numpy(np.ascontiguousarray(obs)), *extra)
    return tanh_gaussian_action(mean.numpy(), log_std.numpy(), rng, deterministic)
