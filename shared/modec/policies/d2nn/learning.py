"""D2NN's learner: the regular nodes by SAC under each row's executed mask, the control nodes by
soft Q-learning on the usage-shaped reward, the usage penalty by dual ascent, and one latency
table per device from its own samples.

Schedules (rates per env step received):

* ``base``: SAC on obs, action, reward, next_obs, terminated and each row's executed module
  mask (``condition="module_mask"``): the regular nodes learn from the executions the control
  nodes chose, as D2NN's regular nodes do (no masks of other budgets mixed in). ``--sac.*``.
* ``control``: D2NN's Q-learning of the control nodes (Liu & Deng 2018: executing the network is
  an MDP whose actions are the control nodes' choices). One decision is an episode of L steps,
  node l choosing layer l's subset; it is replayed from the row's executed mask. The reward,
  paid after the last node (no discount within a decision), is

      R_ctrl = r - lambda * executed_fraction - miss_penalty * deadline_miss

  with r the task reward of the step the mask decided. Each node regresses its Q of the subset
  that ran on the next node's soft value ``alpha * log E_ref[exp(Q' / alpha)]`` over the subsets
  that were allowed to it (E_ref: under the nodes' reference policy), the last node on R_ctrl.
  Twin Q-networks (the acting one and a second kept on the learner; the minimum of their
  targets is used), targets copied every update (``control_tau`` = Table A.7's "temperature
  1.0" read as the target update rate, as modec reads Table A.4's); the soft Q-learning
  temperature ``control_alpha`` is fixed.

The usage penalty's coefficient lambda is not given by the seed. It is a Lagrange multiplier for
"misses at most ``miss_target`` of the decisions": after every control update
``lambda <- clip(lambda + dual_lr * (recent miss rate - miss_target), 0, lambda_max)``, the
recent miss rate being over the latest ``dual_window`` rows the control nodes decided (sampling
rows left out), measured in :meth:`D2NNLearner.maintain`. The constraint itself is met by the
acting rule (only subsets that fit the device's latency table are allowed); lambda pays for
using fewer modules when jitter beyond the table's bounds makes misses too frequent, and it
relaxes to 0 while they are rare.

Latency tables are fitted outside the schedules (:meth:`D2NNLearner.maintain`), as soon as a
device has ``latency_samples`` rows and after every ``latency_refit_every`` new ones.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from modec.emulation.devices import PROFILES
from modec.imitation.config import LearningPlan
from modec.learning.replay import ReplayBuffer
from modec.learning.schedule import Schedule, after_sac
from modec.learning.scheduled import ScheduledLearner
from modec.policies.base import EnvSpec
from modec.policies.d2nn.config import D2NNConfig
from modec.policies.d2nn.latency import LatencyFitter
from modec.policies.d2nn.networks import ControlNodes, D2NNNetwork, check_net, subset_index
from modec.policies.sac import SAC_FIGURES, ActingUpdate, acting_schedule, describe_learning, make_critic
from modec.sac.config import SACConfig
from modec.sac.learning import SAC
from modec.topology import ModularNetConfig

CONTROL_COLUMNS = (
    "obs",
    "module_mask",
    "reward",
    "deadline_miss",
    "executed_fraction",
    "control_slack",
    "control_fit",
    "control_sampled",
)
CONTROL_FIGURES: dict[str, tuple[str, str]] = {
    "q_loss": ("control nodes' Q loss", "R_ctrl^2"),
    "q_mean": ("control nodes' Q", "R_ctrl"),
    "entropy": ("control nodes' entropy", "nats"),
    "r_ctrl": ("control reward", "R_ctrl"),
    "lambda": ("usage penalty", "lambda"),
    "recent_miss_rate": ("recent miss rate", "fraction of decisions"),
}
LATENCY_FIGURES: dict[str, tuple[str, str]] = {
    **{f"{device}_fixed_ms": ("latency table, fixed part", "ms") for device in PROFILES},
    **{f"{device}_full_bound_ms": ("latency table, full network bound", "ms") for device in PROFILES},
    **{f"{device}_margin": ("latency table margin", "fraction of prediction") for device in PROFILES},
    **{f"{device}_abs_error_ms": ("latency table error, predicted vs charged", "ms") for device in PROFILES},
}


class D2NNLearner(ScheduledLearner[D2NNNetwork]):
    """All of D2NN's training, behind the PolicyLearner interface."""

    def __init__(
        self,
        env: EnvSpec,
        net: ModularNetConfig,
        sac: SACConfig,
        d2nn: D2NNConfig,
        seed: int,
        learning: LearningPlan | None = None,
    ) -> None:
        check_net(net)
        self.env, self.net, self.d2nn, self.learning = env, net, d2nn, learning or LearningPlan()
        network = D2NNNetwork(env, net, d2nn.control_hidden)
        self.sac = SAC(
            network.base,
            env.obs_dim,
            env.action_dim,
            sac,
            seed=seed,
            condition="module_mask",
            critic=make_critic(env, sac),
            n_tasks=env.n_tasks,
        )
        self.q1 = network.control  # the acting control nodes
        self.q2 = ControlNodes(env, net, d2nn.control_hidden)  # their twin, on the learner only
        self.q1_target = copy.deepcopy(self.q1).requires_grad_(False)
        self.q2_target = copy.deepcopy(self.q2).requires_grad_(False)
        self.control_opt = torch.optim.Adam(
            [*self.q1.parameters(), *self.q2.parameters()], lr=d2nn.control_lr, fused=True
        )
        self._online: list[Tensor] = [*self.q1.parameters(), *self.q2.parameters()]
        self._targets: list[Tensor] = [*self.q1_target.parameters(), *self.q2_target.parameters()]
        self.fitter = LatencyFitter(
            network.latency, d2nn.latency_samples, d2nn.latency_quantile, d2nn.latency_refit_every
        )
        self.penalty = d2nn.lambda_init  # lambda
        self.recent_miss_rate: float | None = None
        control = Schedule(
            "control",
            d2nn.control_ratio,
            d2nn.control_batch,
            after_sac(sac, d2nn.control_batch),
            CONTROL_COLUMNS,
            ("control nodes", "their twin"),
            stop_step=d2nn.control_steps,
        )
        base = acting_schedule("base", sac, self.learning, ("module_mask",), ("regular nodes", "critic", "log_alpha"))
        self.acting = ActingUpdate(self.sac, self.learning, base, lambda: self.done("base"))
        super().__init__(network, [(base, self.acting), (control, self._control_update)])

    # ---------------------------------------------------------------- control nodes
    def _node_inputs(self, nodes: ControlNodes, minibatch: dict[str, Tensor]) -> list[Tensor]:
        """Each node's input for each row, as it was when the row was decided: L x (B, n_in)."""
        obs, mask = minibatch["obs"], minibatch["module_mask"]
        batch, layers = mask.shape[:2]
        features = nodes.features(obs)
        known = ~minibatch["control_sampled"]
        slack = minibatch["control_slack"]
        inputs = []
        for layer in range(layers):
            before = mask.clone()
            before[:, layer:] = False  # the modules chosen by the nodes before this one
            inputs.append(nodes.inputs(features, before.reshape(batch, -1), slack[:, layer], known))
        return inputs

    def _control_update(self, minibatch: dict[str, Tensor]) -> dict[str, float]:
        mask, fit = minibatch["module_mask"], minibatch["control_fit"].long()
        layers = mask.shape[1]
        r_ctrl = (
            minibatch["reward"]
            - self.penalty * minibatch["executed_fraction"]
            - self.d2nn.miss_penalty * minibatch["deadline_miss"].float()
        )
        actions = subset_index(mask)  # (B, L): the subset each node chose
        if bool((actions < 0).any()):
            raise ValueError("a row's module_mask has a layer with no module: executed masks have one at least")
        with torch.no_grad():
            t1, t2 = self._node_inputs(self.q1_target, minibatch), self._node_inputs(self.q2_target, minibatch)
            targets = []
            for layer in range(layers):
                if layer == layers - 1:
                    targets.append(r_ctrl)
                    continue
                q_next = torch.minimum(
                    self.q1_target.q(layer + 1, t1[layer + 1]), self.q2_target.q(layer + 1, t2[layer + 1])
                )
                allowed = self.q1.allowed(fit[:, layer + 1])
                targets.append(self.q1.soft_value(q_next, allowed, self.d2nn.control_alpha))
        x1, x2 = self._node_inputs(self.q1, minibatch), self._node_inputs(self.q2, minibatch)
        loss = torch.zeros(())
        q_taken, entropy = [], []
        for layer in range(layers):
            a = actions[:, layer : layer + 1]
            q1_all = self.q1.q(layer, x1[layer])
            q1 = q1_all.gather(1, a).squeeze(1)
            q2 = self.q2.q(layer, x2[layer]).gather(1, a).squeeze(1)
            loss = loss + F.mse_loss(q1, targets[layer]) + F.mse_loss(q2, targets[layer])
            q_taken.append(q1.detach())
            with torch.no_grad():  # the entropy of the acting policy over what was allowed
                log_pi = self.q1.log_policy(q1_all, self.q1.allowed(fit[:, layer]), self.d2nn.control_alpha)
                entropy.append(-(log_pi.exp() * log_pi.masked_fill(log_pi.isinf(), 0.0)).sum(-1).mean())
        loss = loss / layers
        self.control_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.control_opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._targets, self._online, self.d2nn.control_tau)
        figures = {
            "q_loss": loss.item(),
            "q_mean": torch.stack(q_taken).mean().item(),
            "entropy": torch.stack(entropy).mean().item(),
            "r_ctrl": r_ctrl.mean().item(),
            "lambda": self.penalty,  # the value this update's reward used
        }
        if self.recent_miss_rate is not None:
            figures["recent_miss_rate"] = self.recent_miss_rate
        self._dual_step()
        return figures

    def _dual_step(self) -> None:
        """lambda <- clip(lambda + dual_lr * (recent miss rate - target), 0, lambda_max)."""
        if self.recent_miss_rate is None:
            return
        step = self.d2nn.dual_lr * (self.recent_miss_rate - self.d2nn.miss_target)
        self.penalty = min(self.d2nn.lambda_max, max(0.0, self.penalty + step))

    # ---------------------------------------------------------------- upkeep
    def maintain(
        self, replay: ReplayBuffer, received_by_device: Mapping[str, int], background: bool = False
    ) -> dict[str, float]:
        """Fit each device's latency table that is due (its figures: the weights change), and
        measure the recent miss rate of the control nodes' decisions (for lambda)."""
        if len(replay) == 0:
            return {}
        decided = ~replay["control_sampled"]
        misses = replay["deadline_miss"][decided][-self.d2nn.dual_window :]
        self.recent_miss_rate = float(misses.mean()) if len(misses) else None
        return super().maintain(replay, received_by_device, background)

    def state_dict(self) -> dict[str, Any]:
        return {
            **super().state_dict(),
            "sac": self.sac.state_dict(),  # the regular nodes are SAC's actor
            "q1": self.q1.state_dict(),
            "q2": self.q2.state_dict(),
            "q1_target": self.q1_target.state_dict(),
            "q2_target": self.q2_target.state_dict(),
            "control_opt": self.control_opt.state_dict(),
            "latency": self.network.latency.state_dict(),
            "fitter": self.fitter.state_dict(),
            "penalty": self.penalty,
            "recent_miss_rate": self.recent_miss_rate,
            "acting": self.acting.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.sac.load_state_dict(state["sac"])
        self.q1.load_state_dict(state["q1"])
        self.q2.load_state_dict(state["q2"])
        self.q1_target.load_state_dict(state["q1_target"])
        self.q2_target.load_state_dict(state["q2_target"])
        self.control_opt.load_state_dict(state["control_opt"])
        self.network.latency.load_state_dict(state["latency"])
        self.fitter.load_state_dict(state["fitter"])
        self.penalty = float(state["penalty"])
        recent = state["recent_miss_rate"]
        self.recent_miss_rate = None if recent is None else float(recent)
        self.acting.load_state_dict(state["acting"])

    def describe(self) -> dict[str, Any]:
        return {
            "sac": self.sac.config.model_dump(mode="json"),
            "d2nn": self.d2nn.model_dump(mode="json"),
            **super().describe(),
            **describe_learning(self.learning),
            "latency_tables": {d: dict(v) for d, v in self.fitter.log.items()},
            "r_ctrl": f"task reward - lambda * executed_fraction - {self.d2nn.miss_penalty} * deadline_miss",
            "lambda": round(self.penalty, 6),
            "recent_miss_rate": self.recent_miss_rate,
        }


FIGURES = {"base": SAC_FIGURES, "control": CONTROL_FIGURES, "adapter": LATENCY_FIGURES}
__all__ = ["CONTROL_COLUMNS", "FIGURES", "D2NNLearner"]
