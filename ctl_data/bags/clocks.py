"""Clock domains of a bag: header stamps against the recorder's receive times, per topic.

A message's header stamp is the better measurement of when a thing happened (the sensor's own
time), but it is only comparable with other topics when every stamper shares a clock. Many real
bags mix clocks: a robot stamps its odometry with seconds since it booted (or simulated time),
while the recorder stamps a header-less Twist command with its wall clock. The receive (log)
times of the bag are on one clock for every topic, so they measure each topic's offset:

- per topic, ``offset = median(header - receive)`` over its first messages with a header
  (:func:`survey_clocks`), and
  the spread (5th to 95th percentile) of ``header - receive``;
- a topic whose |offset| is above :data:`OTHER_CLOCK_S` is on another clock. Where the spread is
  small (below :data:`STEADY_S`: a steady offset, the clocks tick together) its header stamps are
  kept and shifted by the offset, shared by every topic of that clock (topics whose offsets are
  within :data:`SAME_CLOCK_S` of each other: the relative timing of their headers is kept);
  where it is not steady, its receive times are used;
- topics whose headers agree with the receive times (within :data:`OTHER_CLOCK_S`, transport
  delay and jitter) keep their header stamps.

``topics.clock`` = ``header`` keeps every header stamp as it is, ``receive`` uses the receive
time of every message. Pure, apart from :func:`survey_clocks`, which reads a bag's first messages.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ctl_data.bags.decode import stamp_ns

#: |median(header - receive)| above this (s): the topic's headers are on another clock.
OTHER_CLOCK_S = 1.0
#: 5th-95th percentile spread of header - receive (s) below which an offset is steady.
STEADY_S = 0.5
#: Offsets (s) this close together are one clock (shared offset).
SAME_CLOCK_S = 1.0
#: Messages per topic read to measure its offset (fewer of the heavy clouds and images), and
#: the most seconds of the bag read for them (a rare topic does not make the whole bag read).
CLOCK_SAMPLES, HEAVY_SAMPLES, CLOCK_WINDOW_S = 100, 20, 30.0
HEAVY_TYPES = ("sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/Image",
               "sensor_msgs/msg/CompressedImage")
NS = 1_000_000_000


@dataclass(frozen=True)
class TopicClock:
    """One topic's header clock against the receive times."""

    topic: str
    samples: int  # messages with a non-zero header stamp read
    offset_ns: int  # median(header - receive)
    spread_ns: int  # 95th - 5th percentile of header - receive
    # "header": kept; "shifted": header - shift_ns; "receive": receive times
    placed: str = "header"
    shift_ns: int = 0

    def describe(self) -> dict[str, Any]:
        """For the manifest (a topic without header stamps is placed at its receive times)."""
        return {"samples": self.samples, "offset_s": round(self.offset_ns / NS, 6),
                "spread_s": round(self.spread_ns / NS, 6),
                "placed": self.placed if self.samples else "receive (no header)",
                "shift_s": round(self.shift_ns / NS, 6)}


def message_header_ns(msg: Any) -> int:
    """The header stamp of a message (a TFMessage: of its first transform); 0 if none."""
    header = getattr(msg, "header", None)
    if header is None:
        transforms = getattr(msg, "transforms", None)
        if transforms:
            header = transforms[0].header
    return stamp_ns(header.stamp) if header is not None else 0


def topic_clock(topic: str, header_ns: np.ndarray, log_ns: np.ndarray) -> TopicClock:
    """The offset and spread of one topic's header stamps (0 where a header is zero: skipped)."""
    have = header_ns > 0
    if not have.any():
        return TopicClock(topic, 0, 0, 0)
    d = header_ns[have].astype(np.int64) - log_ns[have].astype(np.int64)
    lo, med, hi = np.percentile(d.astype(np.float64), [5, 50, 95])
    return TopicClock(topic, int(have.sum()), int(med), int(hi - lo))


def place(clocks: Iterable[TopicClock], mode: str = "auto") -> dict[str, TopicClock]:
    """Decide, per topic, where its messages are placed in time (module doc)."""
    out: dict[str, TopicClock] = {}
    other: list[TopicClock] = []
    for c in clocks:
        if mode == "receive":
            out[c.topic] = _with(c, "receive", 0)
        elif mode == "header" or c.samples == 0 or abs(c.offset_ns) <= OTHER_CLOCK_S * NS:
            out[c.topic] = c
        elif c.spread_ns > STEADY_S * NS:
            out[c.topic] = _with(c, "receive", 0)
        else:
            other.append(c)
    other.sort(key=lambda c: c.offset_ns)
    groups: list[list[TopicClock]] = []
    for c in other:
        if groups and c.offset_ns - groups[-1][-1].offset_ns <= SAME_CLOCK_S * NS:
            groups[-1].append(c)
        else:
            groups.append([c])
    for g in groups:
        shift = int(np.median([c.offset_ns for c in g]))
        for c in g:
            out[c.topic] = _with(c, "shifted", shift)
    return out


def _with(c: TopicClock, placed: str, shift: int) -> TopicClock:
    return TopicClock(c.topic, c.samples, c.offset_ns, c.spread_ns, placed, shift)


def survey_clocks(bag: Any, topics: Iterable[str], samples: int = CLOCK_SAMPLES
                  ) -> list[TopicClock]:
    """Read the first ``samples`` messages of each topic (:data:`HEAVY_SAMPLES` of a cloud or
    image topic; all of a topic with fewer), within the bag's first :data:`CLOCK_WINDOW_S`
    seconds, and measure each topic's header clock."""
    wanted = [t for t in dict.fromkeys(topics) if t in bag.topics]
    seen: dict[str, list[tuple[int, int]]] = {t: [] for t in wanted}
    need = {t: min(HEAVY_SAMPLES if bag.topics[t].msgtype in HEAVY_TYPES else samples,
                   max(1, int(bag.topics[t].count or samples))) for t in wanted}
    left = set(wanted)
    stop = bag.start_ns + int(CLOCK_WINDOW_S * NS)
    if left:
        for topic, _, log_ns, msg in bag.messages(wanted):
            if log_ns > stop:
                break
            rows = seen[topic]
            if len(rows) < need[topic]:
                rows.append((message_header_ns(msg), log_ns))
                if len(rows) == need[topic]:
                    left.discard(topic)
                    if not left:
                        break
    out = []
    for t in wanted:
        a = np.array(seen[t], dtype=np.int64).reshape(-1, 2)
        out.append(topic_clock(t, a[:, 0], a[:, 1]))
    return out


def placed_ns(clock: TopicClock | None, header_ns: int, log_ns: int) -> int:
    """Where one message goes in time: its header stamp (shifted onto the receive clock where
    its topic's headers are on another clock) or its receive time (no header, or ``receive``)."""
    if header_ns <= 0:
        return log_ns
    if clock is None or clock.placed == "header":
        return header_ns
    if clock.placed == "shifted":
        return header_ns - clock.shift_ns
    return log_ns


def summary(clocks: dict[str, TopicClock]) -> str | None:
    """One line naming the topics moved onto the receive clock, or None where none is."""
    moved = [c for c in clocks.values() if c.placed != "header"]
    if not moved:
        return None
    parts = []
    for shift in sorted({c.shift_ns for c in moved if c.placed == "shifted"}):
        group = [c for c in moved if c.placed == "shifted" and c.shift_ns == shift]
        spread = max(c.spread_ns for c in group) / NS
        parts.append(f"{', '.join(c.topic for c in group)}: header stamps {abs(shift) / NS:.3f} "
                     f"s {'behind' if shift < 0 else 'ahead of'} the receive times (steady "
                     f"within {spread:.3f} s), shifted onto them")
    unsteady = [c for c in moved if c.placed == "receive" and c.samples]
    if unsteady:
        parts.append(f"{', '.join(c.topic for c in unsteady)}: header stamps on another clock "
                     "and not steady, placed at the receive times")
    forced = [c for c in moved if c.placed == "receive" and not c.samples]
    if forced and not parts:
        return None  # topics.clock=receive on header-less topics only: nothing moved
    kept = [c.topic for c in clocks.values() if c.placed == "header" and c.samples]
    return ("; ".join(parts) + (f" (headers kept: {', '.join(kept)})" if kept else ""))
