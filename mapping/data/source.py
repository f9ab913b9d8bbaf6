"""The data a run reads: a synthetic world or a nuScenes dataset, behind one small protocol.

DataStore is everything label generation (mapping.labels) and training (mapping.train)
ask of their data; two classes implement it:

- mapping.data.store.WorldStore: a simulated synthetic world folder (source=synthetic,
  the `world` group; simulated on first use);
- mapping.data.nuscenes.store.NuScenesStore: a nuScenes download read through
  nuscenes-devkit (source=nuscenes, the `nuscenes` group).

Conventions are those of mapping.data.records: file references are relative to `root`,
poses are 4x4 float64, split names are "train" / "val". A location is a place its trips
share (trips of one location may be reconstructed together); every location belongs to
one split. `name` keys the on-disk caches made from the store (segmentations,
reconstructions, label stores under <data_root>/<stage>/<name>/), so it changes whenever
what the store returns changes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from mapping.data.provenance import Provenance
from mapping.data.records import Frame, Location, Sample, Trip

if TYPE_CHECKING:
    from mapping.data.nuscenes.adapter import NuScenesConfig
    from mapping.data.synthetic.config import WorldConfig

SOURCES = ("synthetic", "nuscenes")


@runtime_checkable
class DataStore(Protocol):
    """Read access to trips, keyframe samples and LiDAR of one dataset."""

    root: Path  # the folder records' file references are relative to

    @property
    def name(self) -> str:
        """Folder name of this data's caches (unique per dataset and store options)."""
        ...

    @property
    def provenance(self) -> Provenance:
        """This data's identity (mapping.data.provenance): what every artefact made from it records."""
        ...

    def locations(self) -> tuple[Location, ...]:
        """Every location with its trip tokens and split."""
        ...

    def trip(self, location: str, token: str) -> Trip:
        """Trip `token` of `location` (Trip.location == location)."""
        ...

    def trips(self, split: str | None = None) -> tuple[Trip, ...]:
        """The trips of a split's locations (every trip for None), in location order."""
        ...

    def samples(self, split: str | None = None) -> tuple[Sample, ...]:
        """Every keyframe of the split as a Sample: cameras in its ego frame, GT in its ego frame."""
        ...

    def path(self, ref: str) -> Path:
        """The file a record's reference names."""
        ...

    def ground_lidar(self, frame: Frame) -> np.ndarray:
        """(Q, 3) float64 LiDAR returns of the ground in the frame's ego frame (the reconstruction's z targets)."""
        ...


@dataclass(frozen=True)
class SourceConfig:
    """Hydra group `source` (conf/source/): which data the entry scripts open."""

    kind: str = "synthetic"  # one of SOURCES

    def __post_init__(self) -> None:
        if self.kind not in SOURCES:
            raise ValueError(f"source.kind: unknown source {self.kind!r}; available: {', '.join(map(repr, SOURCES))}")


def open_source(source: SourceConfig, data_root: str | Path, *, world: WorldConfig | None = None,
                nuscenes: NuScenesConfig | None = None, device: str = "cpu", progress: bool = True) -> DataStore:
    """The store of a run: the synthetic world (simulated first if missing) or the nuScenes dataset."""
    if source.kind == "nuscenes":
        if nuscenes is None:
            raise ValueError("source=nuscenes needs the nuscenes config group (conf/source/nuscenes.yaml adds it)")
        from mapping.data.nuscenes.store import NuScenesStore  # noqa: PLC0415 (needs the devkit extra)

        return NuScenesStore.open(nuscenes, data_root)
    if world is None:
        raise ValueError("source=synthetic needs the world config group")
    from mapping.data.simulate import simulate_world  # noqa: PLC0415 (heavy: warp, the simulator)

    return simulate_world(world, data_root, device=device, progress=progress)
