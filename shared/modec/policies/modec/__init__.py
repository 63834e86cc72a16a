"""``modec``: the deadline-aware soft-modular policy (seed 000; docs/design.md, "MoDeC, as we implement it").

On the device: a per-device adapter turns the step's constraint into a module budget, the module
selection network pi_ms picks the modules, the base network runs only those. On the learner: the
base network by SAC under each row's mask, the iterative selector pi_ims by RL on R_ims, pi_ms by
distillation from pi_ims, and each adapter from its device's latency samples
(:mod:`modec.policies.modec.learning`).
"""

from __future__ import annotations

from modec.policies.base import EnvSpec, PolicyBuilder
from modec.policies.modec.acting import ModecPolicy, modec_units
from modec.policies.modec.config import MODEC_PRESETS, ModecConfig
from modec.policies.modec.learning import FIGURES, ModecLearner
from modec.policies.registry import register
from modec.sac.config import SACConfig
from modec.topology import ModularNetConfig
from modec.transitions import Column, TransitionSpec


class ModecBuilder(PolicyBuilder[ModecConfig]):
    name = "modec"
    config_class = ModecConfig
    figures = FIGURES

    def identity(self) -> dict[str, object]:
        """What of its settings shapes its networks (a checkpoint must agree on it)."""
        return self.config.model_dump(mode="json", include={"selector", "selector_hidden", "adapter_hidden"})

    def spec(self, env: EnvSpec, net: ModularNetConfig) -> TransitionSpec:
        return TransitionSpec.of(
            env.obs_dim,
            env.action_dim,
            executed=[
                Column("module_mask", "bool", (net.layers, net.modules), "modules that ran, per layer"),
                Column("module_budget", "int16", doc="modules the adapter allowed (k)"),
            ],
            obs_dtype=env.obs_dtype,
        )

    def make_policy(self, env: EnvSpec, net: ModularNetConfig, device: str = "orin", seed: int = 0) -> ModecPolicy:
        return ModecPolicy(env, net, self.config, device, seed)

    def make_learner(self, env: EnvSpec, net: ModularNetConfig, sac: SACConfig, seed: int) -> ModecLearner:
        return ModecLearner(env, net, sac, self.config, seed, self.learning)


BUILDER = register(ModecBuilder())
__all__ = ["BUILDER", "MODEC_PRESETS", "ModecBuilder", "ModecConfig", "ModecLearner", "ModecPolicy", "modec_units"]
