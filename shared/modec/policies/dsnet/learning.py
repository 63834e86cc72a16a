"""DS-Net's learner: SAC on the slimmable actor, conditioned on each row's width, and each
device's latency table fitted from that device's own samples.

* ``sac``: one schedule (rate and minibatch: ``--sac.*``; ``--sac-preset paper`` is Table A.9's)
  on obs, action, reward, next_obs, terminated and the row's executed ``width_option``, passed to
  the actor as its condition, so the actor is trained at the width the device ran. The critic is
  SAC's twin critic (Table A.2's on pixels): DS-Net slims the actor only. Since a device runs
  few widths once its table is fitted (on Orin, at 12 ms, only 0.125 and 0.25 fit), a share
  ``width_mix`` of each minibatch's rows is trained at another width instead, drawn by the
  sandwich rule of slimmable networks spread over rows: the largest width, the smallest, or a
  uniformly random one, a third each. So every width acts well, the full one included. (The
  critic scores (state, action) whatever width ran: training the actor at another width is sound.)
* latency tables, outside the schedules (:meth:`DSNetLearner.maintain`, every 0.5 s): a device's
  row of the :class:`modec.policies.choices.ChoiceLatency` in the acting network is fitted by a
  :class:`modec.policies.choices.ChoiceFitter` once it has ``latency_samples`` rows, and refitted
  every ``latency_refit_every`` new rows; the learner then publishes the weights with the table.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from modec.emulation.devices import PROFILES
from modec.imitation.config import LearningPlan
from modec.learning.scheduled import ScheduledLearner
from modec.policies.base import EnvSpec
from modec.policies.choices import ChoiceFitter
from modec.policies.dsnet.config import DSNetConfig
from modec.policies.dsnet.networks import FULL, RATIOS, SlimmableActor, make_actor
from modec.policies.dsnet.pixels import SlimmablePixelActor
from modec.policies.sac import SAC_FIGURES, ActingUpdate, acting_schedule, describe_learning, make_critic
from modec.sac.config import SACConfig
from modec.sac.learning import SAC

COLUMN = "width_option"
LATENCY_FIGURES: dict[str, tuple[str, str]] = {
    f"{device}_largest_bound_ms": ("latency bound of the full width", "ms") for device in PROFILES
}
FIGURES = {"sac": SAC_FIGURES, "adapter": LATENCY_FIGURES}  # maintain's figures plot as "adapter"


class DSNetLearner(ScheduledLearner[SlimmableActor | SlimmablePixelActor]):
    """All of DS-Net's training, behind the PolicyLearner interface."""

    def __init__(
        self,
        env: EnvSpec,
        image_size: int,
        sac: SACConfig,
        dsnet: DSNetConfig,
        seed: int,
        learning: LearningPlan | None = None,
    ) -> None:
        self.dsnet, self.learning = dsnet, learning or LearningPlan()
        network = make_actor(env, dsnet, image_size)
        self.sac = SAC(
            network,
            env.obs_dim,
            env.action_dim,
            sac,
            seed=seed,
            condition=COLUMN,
            critic=make_critic(env, sac),
            n_tasks=env.n_tasks,
        )
        self.fitter = ChoiceFitter(
            network.latency, COLUMN, dsnet.latency_samples, dsnet.latency_quantile, dsnet.latency_refit_every
        )
        self.generator = torch.Generator().manual_seed(seed + 1)  # the widths rows are mixed to
        schedule = acting_schedule("sac", sac, self.learning, (COLUMN,), ("slimmable actor", "critic", "log_alpha"))
        self.acting = ActingUpdate(self.sac, self.learning, schedule, lambda: self.done("sac"), self.mix_widths)
        super().__init__(network, [(schedule, self.acting)])

    def mix_widths(self, minibatch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The minibatch with a share ``width_mix`` of its rows at a sandwich-rule width."""
        options = minibatch[COLUMN].long()
        share = self.dsnet.width_mix
        rows = torch.rand(options.shape[0], generator=self.generator) < share
        n = int(rows.sum())
        if share <= 0 or n == 0:
            return {**minibatch, COLUMN: options}
        rule = torch.randint(0, 3, (n,), generator=self.generator)  # largest, smallest, random
        random = torch.randint(0, len(RATIOS), (n,), generator=self.generator)
        drawn = torch.where(rule == 0, FULL, torch.where(rule == 1, 0, random))
        mixed = options.clone()
        mixed[rows] = drawn
        return {**minibatch, COLUMN: mixed}

    # ---------------------------------------------------------------- latency tables
    # ---------------------------------------------------------------- bookkeeping
    def state_dict(self) -> dict[str, Any]:
        return {
            **super().state_dict(),
            "sac": self.sac.state_dict(),  # the actor holds the latency table (buffers)
            "fitter": self.fitter.state_dict(),
            "generator": self.generator.get_state(),
            "acting": self.acting.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.sac.load_state_dict(state["sac"])
        self.fitter.load_state_dict(state["fitter"])
        self.generator.set_state(state["generator"])
        self.acting.load_state_dict(state["acting"])

    def describe(self) -> dict[str, Any]:
        return {
            "sac": self.sac.config.model_dump(mode="json"),
            "dsnet": self.dsnet.model_dump(mode="json"),
            **super().describe(),
            **describe_learning(self.learning),
            "width_ratios": list(RATIOS),
            "latency_table": {d: dict(v) for d, v in self.fitter.log.items()},
            "width_training": f"executed width, {self.dsnet.width_mix:g} of rows by the sandwich rule",
        }


__all__ = ["COLUMN", "FIGURES", "DSNetLearner"]
