"""The drive of the robot, measured on its bag for ``ctl-data init-pipeline``: the dead time
and lag of each axis behind the command, the reachable set of commands, and whether the robot
keeps executing a stale command (:mod:`ctl_data.traction.quality` does the measuring), written
into the pipeline's ``traction`` section with the evidence as comments.

The odometry and commands are read by the extraction's own pass over the bag
(:class:`~ctl_data.extract.bag_pass.BagPass`, odometry and commands only), so what is measured
here is what ``extract`` labels.
"""

from __future__ import annotations

from pathlib import Path

from ctl_data.bags import open_bag
from ctl_data.config import PipelineConfig, TractionConfig
from ctl_data.errors import CtlError
from ctl_data.extract.bag_pass import BagPass, BagProgress, odom_arrays
from ctl_data.traction.inputs import body_twist
from ctl_data.traction.quality import (
    LAG_GAIN,
    REACH_GAIN,
    REACH_MAX_SPREAD,
    DriveEvidence,
    measure_drive,
)


def measure_bag_drive(bag_path: str | Path, cfg: PipelineConfig) -> DriveEvidence | None:
    """Read ``cfg.topics.odom`` and ``.cmd`` of the bag and measure its drive (None: the bag
    has no command or too little of it to fit; a bag the pass cannot read is None too, and
    ``extract`` will say why)."""
    try:
        with open_bag(bag_path) as bag:
            if cfg.topics.cmd not in bag.topics or cfg.topics.odom not in bag.topics:
                return None
            p = BagPass(bag, cfg.topics.model_copy(update={"tf_static": None}), commands=True,
                        cmd_twist_frame=cfg.odometry.cmd_twist_frame)
            p.run(BagProgress(False, 0.0, ""))
    except CtlError:
        return None
    odom_ns, odom, cmd_ns, cmd = odom_arrays(p)
    if not len(odom_ns) or not len(cmd_ns):
        return None
    vel = body_twist(odom, cfg.odometry.twist_frame)
    return measure_drive(odom_ns, vel, cmd_ns, cmd, cfg.traction)


def _comment(text: str) -> list[str]:
    import textwrap

    return [f"  # {line}" for line in textwrap.wrap(text, 92, break_on_hyphens=False)]


def traction_lines(ev: DriveEvidence, t: TractionConfig) -> list[str]:
    """The ``traction`` keys the bag decided, each under its evidence (YAML, indented)."""
    out: list[str] = []
    for a, (name, dk, tk) in enumerate((("forward speed", "actuator_delay_v", "actuator_tau_v"),
                                        ("yaw rate", "actuator_delay_w", "actuator_tau_w"))):
        lag = ev.lag[a]
        fit = (f"fit error {lag.rms:.3g} against {lag.rms_no_lag:.3g} with no lag, over "
               f"{lag.samples} odometry messages; gain {lag.gain:.2f}")
        if lag.found:
            out += _comment(f"The {name} follows the command {lag.delay:.2f} s late, then "
                            f"with a time constant of {lag.tau:.2f} s: the pair that best "
                            f"aligns command and measured motion ({fit}).")
            out += [f"  {dk}: {lag.delay:g}", f"  {tk}: {lag.tau:g}"]
        else:
            out += _comment(f"No lag of the {name} measured: the best pair ({lag.delay:.2f} s "
                            f"dead time, {lag.tau:.2f} s time constant; {fit}) is not "
                            f"{1 - LAG_GAIN:.0%} better than none; the defaults (0) are kept.")
    r = ev.reach
    seen = (f"commands up to {r.cmd_max[0]:.2f} m/s and {r.cmd_max[1]:.2f} rad/s, measured "
            f"(95th percentile of {r.steady} steady moving states) {r.meas_max[0]:.2f} m/s and "
            f"{r.meas_max[1]:.2f} rad/s")
    if r.v is not None or r.w is not None:
        out += _comment(
            f"Commands beyond what the drive reaches ({seen}): the steady motion lies on the "
            f"reachable set '{r.shape}' ({r.cut_share:.0%} of those states beyond it; error "
            f"{r.err:.3g} against {r.err_no_limit:.3g} with no limit; median distance of the "
            f"cut states from its boundary {r.plateau_spread:.0%}). Saturated states are "
            "flagged (saturated_x/_z); saturation: limit labels them against the reachable "
            "command, drop leaves them out of the samples. Measured on this bag's ground: on a "
            "bag with slip everywhere it would read the slip as the limit.")
        if r.v is not None:
            out.append(f"  reachable_v: {r.v:g}     # m/s")
        if r.w is not None:
            out.append(f"  reachable_w: {r.w:g}     # rad/s")
        out += [f"  reachable_shape: {r.shape}", "  saturation: limit"]
    else:
        why = (f"no reachable set explains it clearly (best '{r.shape}': error {r.err:.3g} "
               f"against {r.err_no_limit:.3g}, needs <= {REACH_GAIN:g}x; spread "
               f"{r.plateau_spread:.0%}, needs <= {REACH_MAX_SPREAD:.0%})"
               if r.steady >= 10 else "too few steady moving states to tell")
        out += _comment(f"No command saturation measured ({seen}): {why}; commands are "
                        "taken as reachable (reachable_v/_w null).")
    h = ev.holding
    if h.hold is None:
        out += _comment(f"No command gap longer than stale_cmd_timeout={t.stale_cmd_timeout:g} s "
                        f"to tell whether the robot executes its last command ({h.gaps} gaps "
                        "after a moving command, none checkable): the default is kept.")
    else:
        out += _comment(f"In {h.kept_moving} of {h.kept_moving + h.stopped} command gaps longer "
                        f"than stale_cmd_timeout={t.stale_cmd_timeout:g} s the robot was still "
                        f"moving on its last command {t.stale_cmd_timeout:g} s + its dead time "
                        f"after it ({h.stopped} stopped).")
        out.append(f"  stale_cmd_hold: {str(h.hold).lower()}")
    return out


def summary(ev: DriveEvidence) -> str:
    """The findings in one line (for the command line)."""
    lag = "/".join(f"{a.delay + a.tau:.2f}" if a.found else "-" for a in ev.lag)
    r = ev.reach
    reach = f"{r.v}/{r.w} ({r.shape})" if r.v is not None or r.w is not None else "none"
    hold = {None: "no evidence", True: "holds its last command",
            False: "stops on a stale command"}[ev.holding.hold]
    return f"lag v/w {lag} s, reachable v/w {reach}, {hold}"

