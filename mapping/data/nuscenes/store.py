"""A nuScenes dataset as a DataStore (mapping.data.source): what label generation and training read.

Built on NuScenesAdapter (mapping.data.nuscenes.adapter: scenes as trips with keyframes and sweeps,
each image with its own ego pose, GT from the map expansion, scene-list splits, trip
groups). What the store adds:

- locations: the adapter's multi-trip groups (scenes of one map location and split whose
  keyframe trajectories come within nuscenes.group_distance_m; at most group_max_trips),
  each named `<map location>-<its first scene name>`, e.g. `boston-seaport-scene-0001`,
  trips in name order. A location is a place its scenes share, as in a synthetic world:
  recon.multi_trip groups stay inside one (a recon.group_distance above
  nuscenes.group_distance_m does not merge places). Scenes in no split are left out.
  Location.map_world is empty: the map expansion is queried per keyframe instead.
- trips: the adapter's, with Trip.location the store location's name (its map location:
  map_location).
- samples: keyframes with their cameras in the keyframe's ego frame (keyframe_sample) and
  GT in MapTR's conventions, cached per scene in `<data_root>/nuscenes/<name>/gt/<scene>.json`
  ({provenance, samples}, the record checked when read; atomic writes) when the store has a
  data root; coordinates pass through that JSON (5 decimals, 10 micrometres) either way, so a
  first and a later run see the same GT.
- ground_lidar: the `.pcd.bin` returns moved into the ego frame and flagged by
  mapping.data.lidar.ground_mask with the nuscenes.ground_* settings.
- name: `nuscenes-<version>-<hash>` of the version's scene tokens, the map expansion files
  (names and sizes) and the options that change trips, samples or LiDAR returns; the split
  lists and grouping only rename locations, so they are not in it.

Sample tokens are nuScenes sample tokens, so a label store made from this store is keyed
like MapTR's info files (scripts/export_maptr.py).
"""

from __future__ import annotations

import dataclasses
from functools import cached_property
from pathlib import Path

import numpy as np

from mapping.data.io import DataError, atomic_write_json, config_hash, confined, read_json, safe_name
from mapping.data.provenance import Provenance, check
from mapping.data.lidar import ground_mask, read_frame_lidar
from mapping.data.nuscenes.adapter import NuScenesAdapter, NuScenesConfig, keyframe_sample
from mapping.data.records import Frame, Location, Sample, Trip, VectorMap
from mapping.data.store import vector_map_from_json, vector_map_to_json

NAME_VERSION = 1
MAP_VERSION = 1  # of the GT extraction (mapping.data.nuscenes.maps); recorded in the GT cache's provenance
# NuScenesConfig fields that change what the store returns for a scene (the others: where the data is, splits, grouping)
_CONTENT_FIELDS = ("version", "cameras", "reference_camera", "lidar", "sweeps", "max_camera_offset_s",
                   "max_lidar_offset_s", "ground_band_m", "ground_range_m", "ground_inlier_m")  # fmt: skip


class NuScenesStore:
    """Read access to a nuScenes dataset with WorldStore's interface (mapping.data.source.DataStore)."""

    def __init__(self, adapter: NuScenesAdapter, data_root: str | Path | None = None):
        self.adapter, self.cfg, self.root = adapter, adapter.cfg, adapter.root
        self.data_root = None if data_root is None else Path(data_root)

    @staticmethod
    def open(cfg: NuScenesConfig, data_root: str | Path | None = None, nusc=None) -> "NuScenesStore":
        """The dataset of cfg (nuscenes-devkit loads its tables); GT cached under data_root when given."""
        return NuScenesStore(NuScenesAdapter(cfg, nusc), data_root)

    # ------------------------------------------------------------------ identity

    @cached_property
    def name(self) -> str:
        maps = sorted((p.name, p.stat().st_size) for p in (self.root / "maps" / "expansion").glob("*.json"))
        key = {"version": NAME_VERSION, "scenes": sorted(s["token"] for s in self.adapter.nusc.scene), "maps": maps,
               "options": {k: getattr(self.cfg, k) for k in _CONTENT_FIELDS}}
        return f"nuscenes-{self.cfg.version}-{config_hash(key)}"

    @property
    def provenance(self) -> Provenance:
        """The dataset's identity: the hash in its name (version, scene tokens, map files, content options)."""
        return Provenance("nuscenes", self.name, self.name.rsplit("-", 1)[-1], (("version", self.cfg.version),))

    # ------------------------------------------------------------------ locations and trips

    @cached_property
    def _locations(self) -> dict[str, Location]:
        ad = self.adapter
        out = {}
        for group in ad.trip_groups():
            scenes = tuple(sorted(group))
            name = safe_name(f"{ad.location_of(scenes[0])}-{scenes[0]}", f"{self.root / self.cfg.version}: location")
            out[name] = Location(name, VectorMap(()), scenes, ad.split_of(scenes[0]))
        if not out:
            files = self.cfg.split_files or "the devkit's official split"
            raise DataError(f"{self.root / self.cfg.version}: no scene is in a split ({files}); "
                            "set nuscenes.train_scenes / nuscenes.val_scenes to scene-list files of this dataset")
        return dict(sorted(out.items()))

    @cached_property
    def _location_of_scene(self) -> dict[str, str]:
        return {t: loc.name for loc in self._locations.values() for t in loc.trips}

    def locations(self) -> tuple[Location, ...]:
        return tuple(self._locations.values())

    def location_of(self, scene: str) -> str:
        """The store location of a scene (KeyError for a scene in no split)."""
        if scene not in self._location_of_scene:
            raise KeyError(f"scene {scene!r} is in no split of {self.root / self.cfg.version} (or not in it)")
        return self._location_of_scene[scene]

    def map_location(self, location: str) -> str:
        """The nuScenes map location (map expansion name) of a store location."""
        return self.adapter.location_of(self._location(location).trips[0])

    def _location(self, name: str) -> Location:
        if name not in self._locations:
            shown = ", ".join(list(self._locations)[:5])
            raise KeyError(f"no location {name!r} in {self.root / self.cfg.version}; locations: {shown} ...")
        return self._locations[name]

    def trip(self, location: str, token: str) -> Trip:
        if token not in self._location(location).trips:
            raise KeyError(f"scene {token!r} is not in location {location!r}")
        return dataclasses.replace(self.adapter.trip(token), location=location)

    def trips(self, split: str | None = None) -> tuple[Trip, ...]:
        locs = [loc for loc in self.locations() if split in (None, loc.split)]
        return tuple(self.trip(loc.name, t) for loc in locs for t in loc.trips)

    def path(self, ref: str) -> Path:
        """The file a record's reference (a devkit filename) names, which must lie inside the dataroot."""
        return confined(self.root, ref, f"{self.root}: filename")

    # ------------------------------------------------------------------ samples and LiDAR

    def keyframe_gt(self, scene: str) -> dict[str, VectorMap]:
        """Sample token -> GT in its ego frame for every keyframe of a scene (cached on disk)."""
        safe_name(scene, f"{self.root / self.cfg.version}: scene name")
        path = None if self.data_root is None else self.data_root / "nuscenes" / self.name / "gt" / f"{scene}.json"
        provenance = self.provenance.derived("gt", scene=scene, map_version=MAP_VERSION)
        if path is not None and path.is_file():
            d = read_json(path)
            if isinstance(d, dict) and "provenance" in d and "samples" in d:  # {provenance, samples}; older: samples
                check(Provenance.from_json(d["provenance"], str(path)), provenance, f"GT cache {path}")
                d = d["samples"]
            return {k: vector_map_from_json(v, f"{path}: {k}") for k, v in d.items()}
        map_name = self.adapter.location_of(scene)
        trip = self.adapter.trip(scene)
        d = {f.token: vector_map_to_json(self.adapter.gt_in_ego(map_name, f.ego_to_world)) for f in trip.keyframes}
        if path is not None:
            atomic_write_json(path, {"provenance": provenance.to_json(), "samples": d})
        return {k: vector_map_from_json(v, f"{scene}: {k}") for k, v in d.items()}

    def samples(self, split: str | None = None) -> tuple[Sample, ...]:
        out = []
        for trip in self.trips(split):
            gt = self.keyframe_gt(trip.token)
            for f in trip.keyframes:
                if f.token not in gt:
                    raise DataError(f"GT of scene {trip.token} has no keyframe {f.token} (stale cache under "
                                    f"{self.data_root}/nuscenes/{self.name}?)")
                out.append(keyframe_sample(trip, f, gt[f.token]))
        return tuple(out)

    def ground_lidar(self, frame: Frame) -> np.ndarray:
        pts = read_frame_lidar(self.root, frame)
        c = self.cfg
        mask = ground_mask(pts, band=c.ground_band_m, max_range=c.ground_range_m, inlier=c.ground_inlier_m)
        return pts[mask, :3].astype(np.float64)
