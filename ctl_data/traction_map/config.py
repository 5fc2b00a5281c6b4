"""Typed config of ``ctl-train predict-map`` (its command-line options, validated)."""

from __future__ import annotations

from typing import Any

from pydantic import Field

from ctl_data.overrides import ConfigSection, validate


class TractionMapConfig(ConfigSection):
    """What a traction map is predicted for, and what is written besides the Parquet."""

    speed: float | None = Field(None, ge=-10, le=10, description="Forward speed of the robot "
                                "placed at every cell, m/s: its vx and v_cmd (None: each "
                                "snapshot's state's own).")
    yaw_rate: float | None = Field(None, ge=-10, le=10, description="Yaw rate, rad/s: its wz "
                                   "and w_cmd (None: the state's own).")
    heading: float | None = Field(None, ge=-7, le=7, description="Heading in the odometry "
                                  "frame, rad (None: the state's own yaw).")
    tau: float | None = Field(None, gt=0, le=1e6, description="Threshold of the unfamiliar "
                              "layer, z-units (None: the checkpoint's train.method.tau).")
    max_state_gap: float = Field(1.0, gt=0, le=60, description="A snapshot takes the state "
                                 "nearest its stamp within this many seconds; a snapshot "
                                 "without one is skipped (counted in ctl.skipped).")
    pictures: int = Field(3, ge=0, le=1000, description="Snapshots drawn as PNG, evenly spread "
                          "over those with at least half the most predicted cells of any.")
    torch_threads: int = Field(1, ge=1, le=256, description="torch threads of the "
                               "predictions: one is fastest for these small batches (12 x 12 "
                               "placements a snapshot; more threads only contend).")
    topic: str = Field("/ctl/traction_map", pattern=r"^/[A-Za-z0-9_/]+$",
                       description="MCAP channel of the foxglove.Grid messages.")

    def needs_states(self) -> bool:
        """Whether anything comes from the states table."""
        return self.speed is None or self.yaw_rate is None or self.heading is None

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json")


def traction_map_config(**values: Any) -> TractionMapConfig:
    """The config from option values (None: the default); ConfigError names the key."""
    return validate(TractionMapConfig, {k: v for k, v in values.items() if v is not None},
                    "predict-map")
