"""Typed config of closed-loop navigation (method.md section 8; paper IV.F).

Every number of the controller, its cost, the scenarios and the closed loop lives here; any of
them can be changed with ``--set nav.dotted.key=value`` (``ctl-train navigate``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

from pydantic import Field

from ctl_data.overrides import ConfigSection, apply_overrides, validate


class MppiConfig(ConfigSection):
    """The sampling MPC (MPPI) of paper IV.F."""

    rollouts: int = Field(1024, ge=2, description="Sampled control sequences K per step.")
    horizon: int = Field(30, ge=1, description="Steps T of each rollout.")
    dt: float = Field(0.1, gt=0, description="Rollout step and control period, s (10 Hz).")
    temperature: float = Field(
        1.0, gt=0, description="lambda of the weights exp(-(S_k - min S) / lambda).")
    noise_v: float = Field(0.3, gt=0, description="Std of the forward-speed perturbation, m/s.")
    noise_w: float = Field(0.3, gt=0, description="Std of the yaw-rate perturbation, rad/s.")


class CostConfig(ConfigSection):
    """Stage cost w1 Goal + w2 max(0, r - 1) + w3 |1 - mu| + c_u f, summed over the horizon
    (docs/navigation.md: why these units)."""

    w_goal: float = Field(1.0, ge=0, le=1e6, description="w1: per metre of distance to the "
                          "goal, per step (and once more at the end of the horizon).")
    w_variance: float = Field(1.0, ge=0, le=1e6, description="w2: per unit of the variance "
                              "ratio r above 1, per step (r: see variance; r <= 1 costs "
                              "nothing).")
    w_slip: float = Field(3.0, ge=0, le=1e6, description="w3: per unit of |1 - mu| (traction, "
                          "label units, summed over xi_x and xi_z), per step.")
    unseen: float = Field(0.0, ge=0, le=1e6, description="c_u: per step, times the fraction f "
                          "of the four wheel cells the map has not seen, on top of pricing "
                          "their variance as the most uncertain seen cell of the map.")
    reference_env: str = Field("d1", min_length=1, description="variance=relative: the "
                               "dataset environment whose training split gives s2_ref (d1: the "
                               "park, where the trail was driven).")
    reference_quantile: float = Field(0.5, ge=0, le=1, description="Quantile of the model's "
                                      "predicted s2_x + s2_z over those samples: s2_ref.")
    variance: Literal["tau", "epistemic", "relative"] = Field(
        "tau", description="How r is measured: tau = max over outputs of the predicted "
        "total variance (aleatoric + epistemic, z-units) over tau, the recall filter's "
        "threshold for 'unfamiliar'; epistemic = the same with the epistemic variance only; "
        "relative = (s2_x + s2_z) over s2_ref, the model's own reference variance.")
    tau: float | None = Field(None, gt=0, le=1e6, description="The tau of variance=tau or "
                              "epistemic; null: the checkpoint's train.method.tau.")


class ScenarioConfig(ConfigSection):
    """Start/goal pairs on the park's asphalt whose straight line crosses grass."""

    arc_min: float = Field(12.0, gt=0, description="Shortest route distance start -> goal, m.")
    arc_max: float = Field(20.0, gt=0, description="Longest route distance start -> goal, m.")
    min_grass: float = Field(2.0, ge=0, description="The straight line start -> goal must cross "
                             "at least this much grass (metres of the line on OoD classes).")
    min_depth: float = Field(0.75, ge=0, description="... and reach at least this far into it "
                             "(m from the nearest cell of another class).")
    ood_classes: list[str] = Field(["lawn"], min_length=1, description="Simulator classes that "
                                   "are out of distribution (never driven while recording).")
    goal_radius: float = Field(1.0, gt=0, description="Goal reached within this distance, m.")
    time_base: float = Field(10.0, gt=0, description="Time limit = time_base + time_per_m * "
                             "straight distance, s.")
    time_per_m: float = Field(3.0, ge=0, description="See time_base, s per metre.")


class LoopConfig(ConfigSection):
    """The simulated closed loop."""

    physics_hz: float = Field(50.0, gt=0, description="Robot physics rate (the simulator's).")
    map_size: float = Field(8.0, gt=0, description="Side of the local map the controller reads, "
                            "m (a rollout at 1 m/s for 3 s stays inside 8 m around the robot).")
    torch_threads: int = Field(1, ge=1, description="torch threads of the controller and the "
                               "backbone.")


class NavConfig(ConfigSection):
    """Everything ``ctl-train navigate`` needs besides the checkpoints and the seed."""

    mppi: MppiConfig = Field(default_factory=MppiConfig)
    cost: CostConfig = Field(default_factory=CostConfig)
    scenario: ScenarioConfig = Field(default_factory=ScenarioConfig)
    loop: LoopConfig = Field(default_factory=LoopConfig)
    allow_velocity_ratio: bool = Field(
        False, description="Drive a model whose inputs hold both the measured and the "
        "commanded velocity of one axis (vx with v_cmd, wz with w_cmd: the released code's four "
        "inputs). Refused by default: in a rollout their ratio is the rollout's own previous "
        "traction, so such a model extrapolates the present traction instead of reading the "
        "terrain ahead.")

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


#: What ``--set`` keys of the navigation config start with.
NAV_PREFIX = "nav."


def build_nav_config(overrides: Sequence[str] | dict[str, Any] = ()) -> NavConfig:
    """The defaults with ``nav.key=value`` overrides applied, validated.

    Args:
        overrides: ``nav.dotted.key=value`` strings (``--set``), or a mapping of such
            ``nav.``-prefixed dotted keys to values.

    Raises:
        ConfigError: an override that is not ``nav.key=value``, names an unknown key or a
            section, or gives a value the key refuses (out of range, NaN or infinite, the
            wrong type).
    """
    data = NavConfig().to_dict()
    apply_overrides(data, overrides, NavConfig, prefix=NAV_PREFIX)
    return validate(NavConfig, data, "--set", prefix=NAV_PREFIX)
