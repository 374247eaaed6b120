"""The paper's environments (Appendix J), their target policies, worst actions and settings.

Native batched TorchRL envs (:class:`SliderEnv`, :class:`VehicleEnv`), Gymnasium versions registered
on import (``"lcbt/Slider-v0"``, ``"lcbt/Vehicle2D-v0"``, ``"lcbt/Vehicle5D-v0"``, ``"lcbt/Vehicle-v0"``
with ``n=``), closed-form target policies and worst actions (:mod:`torchrl_lcbt.envs.targets`) and the paper's
settings with builders (:mod:`torchrl_lcbt.envs.settings`); beyond the paper, :class:`SwitchEnv`, the
hard case where a random replacement pays for leaving the target set (:mod:`torchrl_lcbt.envs.switch`).
"""

from torchrl_lcbt.envs._base import CONSTRAINT_TOLERANCE, HORIZON, PaperEnvBase
from torchrl_lcbt.envs.gym_envs import GYM_IDS, SliderGymEnv, VehicleGymEnv, register_envs
from torchrl_lcbt.envs.settings import (
    ALGOS,
    ATTACK_NAMES,
    ENV_NAMES,
    EXTRA_ENV_NAMES,
    SETTINGS,
    EnvSettings,
    get_settings,
    make_attack,
    make_env,
    make_target_policy,
    make_worst_action,
    make_worst_action_policy,
)
from torchrl_lcbt.envs.slider import SliderEnv, sample_slider_start
from torchrl_lcbt.envs.switch import SwitchEnv, SwitchTargetPolicy, SwitchWorstAction
from torchrl_lcbt.envs.targets import (
    SliderTargetPolicy,
    SliderWorstAction,
    VehicleTargetPolicy,
    VehicleWorstAction,
    as_policy,
)
from torchrl_lcbt.envs.vehicle import VehicleEnv, sample_vehicle_start

register_envs()

__all__ = [
    "ALGOS",
    "ATTACK_NAMES",
    "CONSTRAINT_TOLERANCE",
    "ENV_NAMES",
    "EXTRA_ENV_NAMES",
    "GYM_IDS",
    "HORIZON",
    "SETTINGS",
    "EnvSettings",
    "PaperEnvBase",
    "SliderEnv",
    "SliderGymEnv",
    "SliderTargetPolicy",
    "SliderWorstAction",
    "SwitchEnv",
    "SwitchTargetPolicy",
    "SwitchWorstAction",
    "VehicleEnv",
    "VehicleGymEnv",
    "VehicleTargetPolicy",
    "VehicleWorstAction",
    "as_policy",
    "get_settings",
    "make_attack",
    "make_env",
    "make_target_policy",
    "make_worst_action",
    "make_worst_action_policy",
    "register_envs",
    "sample_slider_start",
    "sample_vehicle_start",
]
