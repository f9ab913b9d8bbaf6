"""A reproducible fraction of the training set, chosen by whole trips (scenes).

Semi-supervised fine-tuning and its GT-only twin (paper Fig. 7) train on the GT of a
fraction of the training data. Keyframes of one trip are strongly correlated (consecutive
views of one drive), so the subset takes whole trips, as a nuScenes split takes scenes.

Selection: the trips are ordered by sha256("<seed>/<trip token>") - a seeded order that
does not depend on Python's hash seed, numpy's generator or on which other trips exist -
and the shortest prefix of that order holding at least `fraction` of the keyframes is
taken (at least one trip). Because the order does not depend on the fraction, subsets are
nested: the 5 % subset lies inside the 10 % one, which lies inside the 25 % one.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from mapping.train.dataset import Keyframe


@dataclass(frozen=True)
class Subset:
    """The trips a fraction selects and what they hold."""

    fraction: float  # requested share of the keyframes, in (0, 1]
    trips: tuple[str, ...]  # chosen trip tokens, in selection order
    keyframes: int  # keyframes of the chosen trips
    total_keyframes: int  # keyframes of all trips
    total_trips: int

    @property
    def actual_fraction(self) -> float:
        return self.keyframes / self.total_keyframes

    def describe(self) -> str:
        return (
            f"{len(self.trips)} of {self.total_trips} trips, {self.keyframes} of {self.total_keyframes} keyframes "
            f"({100 * self.actual_fraction:.1f} %, requested {100 * self.fraction:.1f} %)"
        )


def check_fraction(fraction: float, name: str = "fraction") -> float:
    if isinstance(fraction, bool) or not isinstance(fraction, (int, float)):
        raise TypeError(f"{name} must be a number in (0, 1], got {type(fraction).__name__}")
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"{name} must be in (0, 1], got {fraction}")
    return float(fraction)


def trip_order(trips: Sequence[str], seed: int) -> list[str]:
    """The seeded order in which trips enter a subset (stable across processes and machines)."""
    return sorted(trips, key=lambda t: (hashlib.sha256(f"{int(seed)}/{t}".encode()).hexdigest(), t))


def select_trips(counts: Mapping[str, int], fraction: float, seed: int = 0, name: str = "fraction") -> Subset:
    """Trips (token -> number of keyframes) covering at least `fraction` of all keyframes."""
    fraction = check_fraction(fraction, name)
    if not counts:
        raise ValueError(f"{name}: no trips to choose from")
    bad = {t: n for t, n in counts.items() if n < 1}
    if bad:
        raise ValueError(f"{name}: every trip needs >= 1 keyframe, got {bad}")
    total = sum(counts.values())
    target = fraction * total
    chosen, held = [], 0
    for trip in trip_order(list(counts), seed):
        if chosen and held >= target - 1e-9 * total:  # tolerance: 0.1 * 30 is 3.0000000000000004
            break
        chosen.append(trip)
        held += counts[trip]
    return Subset(fraction, tuple(chosen), held, total, len(counts))


def gt_subset(
    frames: Sequence[Keyframe], fraction: float, seed: int = 0, name: str = "data.gt_fraction"
) -> tuple[tuple[Keyframe, ...], Subset]:
    """The keyframes of the trips `select_trips` chooses, in their original order."""
    counts: dict[str, int] = {}
    for k in frames:
        counts[k.sample.trip] = counts.get(k.sample.trip, 0) + 1
    subset = select_trips(counts, fraction, seed, name)
    keep = set(subset.trips)
    return tuple(k for k in frames if k.sample.trip in keep), subset
