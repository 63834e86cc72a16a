"""Hypernetworks of seed 001: H(e_m; Phi) -> theta_m for a functional target (von Oswald et al. 2019; Ha et al. 2016).

* :class:`HyperNetwork` (HN, seed 3.1 eq. 3.1): task embedding -> ReLU MLP -> the whole flat theta at once.
* :class:`ChunkedHyperNetwork` (CHN, seed 3.1.1): [task embedding, chunk embedding] -> ReLU MLP -> one chunk of
  theta; all chunks are concatenated and truncated to the target's parameter count.
* :func:`regulariser` -- the output regulariser of eq. 3.2 that keeps H(e_l) of earlier tasks where it was.
* :func:`initialise` -- Kaiming / Xavier / principled (hyperfan-out) initialisation of the hypernetwork (seed 3.2).
* :func:`make_optimiser` -- Adam / RMSProp / SGD at one learning rate (seed 3.3).
* :func:`build_networks` -- the hypernetwork and target network of a :class:`~modec.clfd.config.ClfdConfig`.

Phi (what eq. 3.2 regularises) is every parameter but the task embeddings: the MLP weights and, for the CHN, the
chunk embeddings (learned and shared across tasks). Task embeddings live in :attr:`task_embeddings`; only the
current task's embedding is trained on a task (it gets no regulariser gradient).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from itertools import pairwise
from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from modec.clfd.config import ClfdConfig, NodeConfig
from modec.clfd.node import NodeField, ParamSpec, StableNodeField, VectorField, linear

INITIALISERS: tuple[str, ...] = ("kaiming", "xavier", "pwi")
OPTIMISERS: dict[str, type[torch.optim.Adam] | type[torch.optim.RMSprop] | type[torch.optim.SGD]] = {
    "adam": torch.optim.Adam,
    "rmsprop": torch.optim.RMSprop,
    "sgd": torch.optim.SGD,
}


class HypernetBase(nn.Module):
    """Base of :class:`HyperNetwork` and :class:`ChunkedHyperNetwork`.

    Shared parts: the target layout, the task embeddings and the ReLU trunk (von Oswald et al. 2019).
    """

    output: nn.Linear

    def __init__(self, target_specs: Sequence[ParamSpec], task_emb_dim: int, in_dim: int, hidden: Sequence[int]):
        super().__init__()
        if not target_specs:
            raise ValueError("the target network has no parameters to generate")
        self.target_specs: tuple[ParamSpec, ...] = tuple(target_specs)
        self.num_outputs: int = sum(s.numel for s in self.target_specs)
        self.task_emb_dim = task_emb_dim
        self.task_embeddings = nn.ParameterList()
        sizes = [in_dim, *hidden]
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in pairwise(sizes))
        self.last_dim = sizes[-1]

    def add_task(self, std: float = 1.0, generator: torch.Generator | None = None) -> int:
        """Append a task embedding e_m ~ N(0, std^2) (seed 3.1) and return its task id."""
        ref = self.output.weight
        emb = torch.randn(self.task_emb_dim, generator=generator, dtype=ref.dtype) * std
        self.task_embeddings.append(nn.Parameter(emb.to(ref.device)))
        return len(self.task_embeddings) - 1

    def phi(self) -> list[nn.Parameter]:
        """Phi: all parameters except the task embeddings (what eq. 3.2 regularises)."""
        return [p for name, p in self.named_parameters() if not name.startswith("task_embeddings")]

    def num_phi(self) -> int:
        return sum(p.numel() for p in self.phi())

    def trunk(self, x: Tensor) -> Tensor:
        for layer in cast(Iterable[nn.Linear], self.hidden):
            x = F.relu(linear(x, layer.weight, layer.bias))
        return x

    @property
    def stacked(self) -> bool:
        """True while the parameters are an ensemble's stacked (S, ...) tensors (:func:`torch.func.functional_call`)."""
        return self.output.weight.dim() == 3

    def _check_embedding(self, emb: Tensor) -> None:
        lead = 1 if self.stacked else 0
        if emb.dim() not in (lead + 1, lead + 2) or emb.shape[-1] != self.task_emb_dim:
            shape = "(S, [M,] E)" if lead else "(E,)"
            raise ValueError(
                f"{type(self).__name__} expects task embeddings of shape {shape} with E = {self.task_emb_dim}, "
                f"got {tuple(emb.shape)}"
            )

    def generate(self, task_id: int) -> Tensor:
        """theta_m = H(e_m; Phi) for a stored task embedding."""
        if not 0 <= task_id < len(self.task_embeddings):
            raise ValueError(f"task id {task_id} out of range; {len(self.task_embeddings)} task embeddings exist")
        return self(self.task_embeddings[task_id])

    @torch.no_grad()
    def snapshot_targets(self, embeddings: Iterable[Tensor]) -> list[Tensor]:
        """H(e_l; Phi*) for the given earlier embeddings, detached: call when a new task starts (eq. 3.2)."""
        return [self(e.detach()).detach().clone() for e in embeddings]

    def pwi_row_variance(self, emb_var: float) -> Tensor:
        raise NotImplementedError


class HyperNetwork(HypernetBase):
    """HN of seed 3.1 (eq. 3.1): theta = W_out relu(... relu(W_1 e + b_1) ...) + b_out, the whole theta at once.

    Table A.1: task embedding 256, hidden [300] x 3. The output layer has one row per target parameter; the rows of
    each target tensor form that tensor's "output head" (von Oswald et al.'s per-tensor heads, fused).
    """

    def __init__(
        self, target_specs: Sequence[ParamSpec], task_emb_dim: int = 256, hidden: Sequence[int] = (300, 300, 300)
    ) -> None:
        super().__init__(target_specs, task_emb_dim, task_emb_dim, hidden)
        self.output = nn.Linear(self.last_dim, self.num_outputs)

    def forward(self, emb: Tensor) -> Tensor:
        """theta = H(e; Phi), a flat vector of the target's parameter count, for each embedding in ``emb``.

        ``emb`` (E,) or (M, E); with an ensemble's stacked parameters (S, E) or (S, M, E), member s using row s.
        """
        self._check_embedding(emb)
        if not self.stacked:
            return self.output(self.trunk(emb))
        x = emb.reshape(emb.shape[0], -1, emb.shape[-1])
        out = linear(self.trunk(x), self.output.weight, self.output.bias)
        return out.reshape(*emb.shape[:-1], self.num_outputs)

    def pwi_row_variance(self, emb_var: float) -> Tensor:
        """Hyperfan-out, weights only: Var = 1 / (d_j d_k Var(e)) for rows of target weights, 0 for target biases."""
        parts = []
        for spec in self.target_specs:
            var = 0.0 if spec.is_bias else 1.0 / (spec.fan_out * self.last_dim * emb_var)
            parts.append(torch.full((spec.numel,), var))
        return torch.cat(parts)


class ChunkedHyperNetwork(HypernetBase):
    """CHN of seed 3.1.1 (von Oswald et al. 2019): theta = concat_c H([e, c_c]; Phi)[:P].

    The chunk embeddings c_1..c_C (C = ceil(P / chunk_size)) are drawn from N(0, 1), learned, shared by all tasks
    and part of Phi. Table A.1: task and chunk embeddings 256, chunk size 8192, hidden [300] x 3.
    """

    def __init__(
        self,
        target_specs: Sequence[ParamSpec],
        task_emb_dim: int = 256,
        chunk_emb_dim: int = 256,
        chunk_size: int = 8192,
        hidden: Sequence[int] = (300, 300, 300),
        chunk_emb_std: float = 1.0,
    ) -> None:
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be positive, got {chunk_size}")
        super().__init__(target_specs, task_emb_dim, task_emb_dim + chunk_emb_dim, hidden)
        self.chunk_size = chunk_size
        self.num_chunks = math.ceil(self.num_outputs / chunk_size)
        self.chunk_embeddings = nn.Parameter(torch.randn(self.num_chunks, chunk_emb_dim) * chunk_emb_std)
        self.output = nn.Linear(self.last_dim, chunk_size)

    def forward(self, emb: Tensor) -> Tensor:
        """theta = H(e; Phi): one batch over the chunk embeddings, flattened and truncated to P."""
        self._check_embedding(emb)
        if not self.stacked:
            if emb.dim() == 2:
                return torch.stack([self(e) for e in emb])
            x = torch.cat([emb.expand(self.num_chunks, -1), self.chunk_embeddings], dim=-1)
            return self.output(self.trunk(x)).reshape(-1)[: self.num_outputs]
        members, width = emb.shape[0], emb.shape[-1]
        e = emb.reshape(members, -1, 1, width)  # (S, M, 1, E)
        tasks = e.shape[1]
        chunks = self.chunk_embeddings.unsqueeze(1).expand(-1, tasks, -1, -1)  # (S, M, C, ce)
        x = torch.cat([e.expand(-1, -1, self.num_chunks, -1), chunks], dim=-1)
        x = x.reshape(members, tasks * self.num_chunks, -1)
        out = linear(self.trunk(x), self.output.weight, self.output.bias)  # (S, M C, chunk)
        flat = out.reshape(members, tasks, -1)[..., : self.num_outputs]
        return flat.reshape(*emb.shape[:-1], self.num_outputs)

    def pwi_row_variance(self, emb_var: float) -> Tensor:
        """One variance for every row: the mean over generated target weights of 1 / (d_j d_k Var(input)).

        A row of the chunk output layer writes the same offset of every chunk, i.e. entries of different target
        tensors, so no per-tensor variance exists; the mean keeps the average generated-weight variance right.
        """
        weights = [s for s in self.target_specs if not s.is_bias] or list(self.target_specs)
        mean_inv_fan = sum(s.numel / s.fan_out for s in weights) / sum(s.numel for s in weights)
        return torch.full((self.chunk_size,), mean_inv_fan / (self.last_dim * emb_var))


def _torch_default_bias(layer: nn.Linear) -> None:
    bound = 1.0 / math.sqrt(layer.in_features)
    nn.init.uniform_(layer.bias, -bound, bound)


def initialise(
    module: nn.Module, scheme: str, *, kaiming_a: float = math.sqrt(5), xavier_gain: float = 1.0, emb_var: float = 1.0
) -> nn.Module:
    """Initialise a hypernetwork's weights in place (seed 3.2) and return it. Embeddings are left alone.

    * ``"kaiming"`` (eq. 3.5): every ``nn.Linear`` weight ~ U(+-sqrt(6 / ((1 + a^2) fan_in))) with a = sqrt(5)
      (Table A.1; torch's default Linear init, bound 1 / sqrt(fan_in)); biases U(+-1 / sqrt(fan_in)).
    * ``"xavier"`` (eq. 3.4): weights ~ U(+-gain sqrt(6 / (fan_in + fan_out))), gain 1.0 (Table A.1); biases as above.
    * ``"pwi"`` -- principled weight initialisation, hyperfan-out, weights only (Chang et al. 2020; eq. 3.6-3.7):
      hidden layers Kaiming fan-in for ReLU (Var = 2 / fan_in) with zero biases; the output layer's rows
      U(+-sqrt(3 Var(H_jk))) with Var(H_jk) = 1 / (d_j d_k Var(e)) and a zero bias.

    Derivation of the pwi output variance. A generated weight of target layer j is w = sum_{k <= d_k} H_k h_k with h
    the hypernetwork's last hidden activation and d_k its width, i.e. the fan-in of the hypernetwork's output layer
    (the seed's "input dimension of the last layer"). With zero-mean H independent of h, Var(w) = d_k Var(H) E[h^2].
    Kaiming fan-in ReLU layers with zero biases keep the second moment: E[relu(z)^2] = Var(z) / 2 and Var(z) =
    fan_in (2 / fan_in) E[h_prev^2], so E[h^2] = E[e^2] = Var(e) (= 1 for N(0, 1) embeddings; for the CHN the input
    [e, c] has variance 1 as well). Hyperfan-out asks the generated weights for the fan-out variance of a directly
    initialised target, Var(w) = 1 / d_j with d_j the fan-out of target layer j (gain 1, as eq. 3.6 is written);
    hence Var(H) = 1 / (d_j d_k Var(e)). Choice: the seed calls d_j "the input dimension of layer j", which is Chang
    et al.'s hyperfan-*in* d_j (the target's fan-in); since the seed uses hyperfan-*out*, d_j is the target layer's
    fan-out here. Weights only: Chang et al.'s variant assumes zero target biases, so rows generating target biases
    get zero weights (generated biases start at 0 and stay trainable). For the CHN see
    :meth:`ChunkedHyperNetwork.pwi_row_variance` (one averaged variance; biases share it).
    """
    if scheme not in INITIALISERS:
        raise ValueError(f"unknown initialiser {scheme!r}; expected one of {INITIALISERS}")
    with torch.no_grad():
        if scheme == "pwi":
            if not isinstance(module, HypernetBase):
                raise ValueError(
                    f"initialiser 'pwi' needs a HyperNetwork or ChunkedHyperNetwork, got {type(module).__name__}"
                )
            if emb_var <= 0:
                raise ValueError(f"emb_var must be positive, got {emb_var}")
            for fc in cast(Iterable[nn.Linear], module.hidden):
                nn.init.kaiming_uniform_(fc.weight, mode="fan_in", nonlinearity="relu")
                nn.init.zeros_(fc.bias)
            out = module.output
            bound = torch.sqrt(3 * module.pwi_row_variance(emb_var)).to(out.weight)
            out.weight.uniform_(-1.0, 1.0).mul_(bound.unsqueeze(-1))
            nn.init.zeros_(out.bias)
            return module
        for layer in module.modules():
            if not isinstance(layer, nn.Linear):
                continue
            if scheme == "kaiming":
                nn.init.kaiming_uniform_(layer.weight, a=kaiming_a)
            else:
                nn.init.xavier_uniform_(layer.weight, gain=xavier_gain)
            if layer.bias is not None:
                _torch_default_bias(layer)
    return module


def make_optimiser(name: str, params: Iterable[Tensor], lr: float = 5e-5) -> torch.optim.Optimizer:
    """Adam, RMSProp or SGD (seed 3.3; case-insensitive) at ``lr`` (Table A.1: 5e-5) with PyTorch defaults."""
    key = name.lower()
    if key not in OPTIMISERS:
        raise ValueError(f"unknown optimiser {name!r}; expected one of {sorted(OPTIMISERS)}")
    if lr <= 0:
        raise ValueError(f"learning rate must be positive, got {lr}")
    return OPTIMISERS[key](params, lr=lr)


def regulariser(
    hnet: HypernetBase, embeddings: Sequence[Tensor], targets: Sequence[Tensor], beta: float = 5e-3
) -> Tensor:
    """Output regulariser of eq. 3.2 (von Oswald et al. 2019): beta/(m-1) sum_{l<m} ||H(e_l, Phi*) - H(e_l, Phi)||^2.

    ``targets[l]`` = H(e_l, Phi*), stored by :meth:`HypernetBase.snapshot_targets` when task m starts; ``embeddings[l]``
    = e_l. Choice: the plain form without look-ahead -- H(e_l, Phi) at the current Phi instead of von Oswald et al.'s
    H(e_l, Phi + dPhi_m) with dPhi_m the candidate optimiser step -- as in Auddy et al.'s simple variant; it is exactly
    0 at the start of a task. The sum is divided by the number of earlier tasks (the seed's m - 1; its l = 0..m-1
    index is off by one), the squared norm sums over all P entries. Earlier embeddings are detached: they stay fixed.
    Returns a 0-dim tensor (0 when there is no earlier task or beta = 0).
    """
    if len(embeddings) != len(targets):
        raise ValueError(f"got {len(embeddings)} earlier embeddings but {len(targets)} stored targets")
    if beta < 0:
        raise ValueError(f"beta must be non-negative, got {beta}")
    ref = hnet.output.weight
    total = ref.new_zeros(())
    if not embeddings or beta == 0:
        return total
    for emb, target in zip(embeddings, targets, strict=True):
        if target.shape != (hnet.num_outputs,):
            raise ValueError(f"stored target has shape {tuple(target.shape)}, expected ({hnet.num_outputs},)")
        total = total + (hnet(emb.detach()) - target.detach()).pow(2).sum()
    return beta * total / len(embeddings)


def build_target(config: ClfdConfig) -> VectorField:
    """The NODE or sNODE target of ``config``."""
    t = config.target
    if isinstance(t, NodeConfig):
        return NodeField(t.state_dim, t.hidden, activation=t.activation, time_input=t.time_input)
    return StableNodeField(
        t.state_dim,
        t.fhat_hidden,
        t.v_hidden,
        alpha=t.alpha,
        eps=t.eps,
        icnn_rehu=t.icnn_rehu,
        psd_rehu=t.psd_rehu,
        fhat_activation=t.fhat_activation,
        time_input=t.time_input,
    )


def build_networks(config: ClfdConfig) -> tuple[HyperNetwork | ChunkedHyperNetwork, VectorField]:
    """Hypernetwork (initialised with ``config.train.initialiser``) and its target for ``config``."""
    target = build_target(config)
    h = config.hypernet
    hnet: HyperNetwork | ChunkedHyperNetwork
    if h.chunked:
        hnet = ChunkedHyperNetwork(
            target.specs, h.task_emb_dim, h.chunk_emb_dim, h.chunk_size, h.hidden, chunk_emb_std=h.task_emb_std
        )
    else:
        hnet = HyperNetwork(target.specs, h.task_emb_dim, h.hidden)
    tr = config.train
    initialise(hnet, tr.initialiser, kaiming_a=tr.kaiming_a, xavier_gain=tr.xavier_gain, emb_var=h.task_emb_std**2)
    return hnet, target
