"""``drnet``: Dynamic Routing Networks (Cai et al., WACV 2021) as the seed's baseline (B.4, Tables A.5, A.6).

DRNet's network is a stack of cells; a cell is a small DAG whose connections each offer several
branches, and a lightweight RouterNet per cell looks at the cell's input and weights each
connection's branches (importance weights, recalibrated with Gumbel-Softmax before the selection
in the original): branches not selected are pruned, not computed. The original trains the routers
with the task loss plus a resource (FLOPs) penalty. Here:

* **Topology** (Table A.5, :mod:`modec.policies.drnet.twins`): a stem, then 2 cells of 1 input
  node and 4 intermediate nodes; node j reads the input node and every intermediate node before
  it, so a cell has 1 + 2 + 3 + 4 = 10 connections, each a conv branch [3x3, 1, C] (C = 128, then
  256) beside a skip. The table's "16-d fc" cannot be one output per connection (10) nor per
  branch (20): it is read as the RouterNet's hidden layer, [3x3, 1, C] + avgpool + 16-d fc, then
  one gate logit per connection (the skip is always available, so only the conv branch is gated).
  The frame reaches cell 1's 128 channels through a stem ([6x6, 2, 64] + maxpool 4, so cell 1 runs
  at 8 x 8 and cell 2 at 4 x 4 from 64 px) and each cell's input node (a 1x1 conv to its width,
  after a maxpool 2 for cell 2); the seed gives neither. Actor and critic heads are 256-d fc x 2
  on the shared trunk: the critic's twin heads read the trunk with every branch open, and the
  critic's loss alone trains the trunk (:mod:`modec.policies.drnet.networks`).
* **Deciding from the constraint on its device**: each router also sees what the step's
  constraint leaves for conv branches, by this device's own latency table (fixed ms + ms per conv
  branch of each cell, and a margin, fitted from the device's samples: :mod:`.latency`; the
  table travels inside the acting network). A router asks for the conv branches whose weight
  beats the skip's (p > 0.5); a guard closes the least confident requested branches that do not
  fit; only open branches are computed and charged. While a device samples, gates of every usage
  are drawn (:mod:`.acting`).
* **Training** (:mod:`.learning`): SAC end to end through straight-through hard gates (no
  Gumbel noise: SAC's action noise explores, and a decision's gates are its router's and guard's
  alone, the same on the learner as on the device), plus a
  usage loss: the ms a request asks beyond what the constraint leaves, at a price lambda each,
  and the ms of that budget it leaves unused, at 1 each (a FLOPs penalty alone would give a router
  no reason to use a budget it has). lambda, the coefficient the seed does not give, is a Lagrange
  multiplier raised or lowered by dual ascent until 5% of requests overshoot (it starts at 19,
  where the loss's minimum does). A fresh router's gates follow its budget feature (connection
  order), so it uses what fits from a device's first fitted step on, and learns which branches.
* **What it executed**: ``branch_mask`` (cells, connections), the conv branches that ran, and
  ``branches_closed``, how many the guard closed. ``executed_fraction`` is the share of conv
  branches that ran (at 64 px every conv branch of either cell is 9.4 MMAC, so it is also the share
  of the conv branches' MACs).

The pixel configuration (``--obs pixels``) runs these convs at ``--net.image-size``; the state
configuration runs fc layers of the same widths over the state + task one-hot, charged as the
pixel twin. ``--net.*`` gives only the image size: DRNet's shapes are ``--drnet.*``.
"""

from __future__ import annotations

from modec.errors import ConfigError
from modec.policies.base import EnvSpec, PolicyBuilder
from modec.policies.drnet.acting import DRNetPolicy, units_for
from modec.policies.drnet.config import DRNetConfig
from modec.policies.drnet.learning import FIGURES, DRNetLearner
from modec.policies.registry import register
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig
from modec.transitions import Column, TransitionSpec


def _image_size(env: EnvSpec, net: ModularNetConfig) -> int:
    """The size the twins are charged at (and, on pixels, the frames'): ``--net.image-size``."""
    if env.pixels and env.image_size != net.image_size:
        raise ConfigError(f"net.image_size {net.image_size} differs from the observation's {env.image_size}")
    return net.image_size


class DRNetBuilder(PolicyBuilder[DRNetConfig]):
    """The ``drnet`` policy: routed cells, SAC with a usage penalty, per-device latency tables."""

    name = "drnet"
    config_class = DRNetConfig
    figures = FIGURES

    def identity(self) -> dict[str, object]:
        return self.config.shapes()

    def spec(self, env: EnvSpec, net: ModularNetConfig) -> TransitionSpec:
        cells, n = len(self.config.cell_widths), self.config.nodes * (self.config.nodes + 1) // 2
        return TransitionSpec.of(
            env.obs_dim,
            env.action_dim,
            executed=[
                Column("branch_mask", "bool", (cells, n), "conv branches that ran, per cell and connection"),
                Column("branches_closed", "int16", doc="requested conv branches the latency guard closed"),
            ],
            obs_dtype=env.obs_dtype,
        )

    def make_policy(self, env: EnvSpec, net: ModularNetConfig, device: str = "orin", seed: int = 0) -> DRNetPolicy:
        return DRNetPolicy(env, self.config, _image_size(env, net), device, seed)

    def make_learner(self, env: EnvSpec, net: ModularNetConfig, sac: SACConfig, seed: int) -> DRNetLearner:
        return DRNetLearner(env, self.config, _image_size(env, net), sac, seed, self.learning)


BUILDER = register(DRNetBuilder())
__all__ = ["BUILDER", "DRNetBuilder", "DRNetConfig", "DRNetLearner", "DRNetPolicy", "units_for"]
