"""Provenance: what a stored artefact was built from, recorded beside it and checked by its readers.

A `Provenance` record names the data an artefact was made from (the DataStore's name and
the hash of its identity: a synthetic world's config hash, a nuScenes store's hash of its
version, scene tokens, map files and options) and, per input, the hash of each config or
upstream artefact that made it (segmenter config, reconstruction config and trips, render
settings, post-processing config, ...). Writers put `to_json()` into the artefact's own
index, written last with it:

    world.json                         "hash" and "config" (the world's record is derived from them)
    segmentations/.../<trip>/provenance.json
    recon/.../<group>/field.json and bev-<hash>/index.json     "provenance"
    labels/.../index.json (label and centreline stores)        "provenance"
    evaluator mask archives (.npz)     a "__provenance__" entry; JSON inputs: a <file>.provenance.json beside

Readers check what they reuse against the record they expect (`check`: every field) or,
for a store given by folder, against the data they read (`check_data`), and refuse a
mismatch with ProvenanceError naming both hashes and what differs. Artefacts written before
these records existed carry none; their folders are still keyed by the same hashes, so they
are reused as before (no cache is re-keyed), and a label store given by folder must then sit
in the folder its data names (see mapping.train.run / scripts/export_maptr.py).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from mapping.data.io import DataError, config_hash

PROVENANCE_VERSION = 1


class ProvenanceError(DataError):
    """An artefact was built from other data or other inputs than its reader expects."""


@dataclass(frozen=True)
class Provenance:
    """What an artefact was built from."""

    kind: str  # what the artefact is: world, nuscenes, segmentation, reconstruction, bev, labels, masks, ...
    data: str  # DataStore.name of the data it was built from (world folder <name>-<hash>, nuscenes-<version>-<hash>)
    data_hash: str  # hash of that data's identity
    inputs: tuple[tuple[str, str], ...] = ()  # (input name, hash or value) of each config / upstream artefact, sorted
    version: int = PROVENANCE_VERSION

    def __post_init__(self) -> None:
        for name in ("kind", "data", "data_hash"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ValueError(f"Provenance.{name} must be a non-empty string, got {getattr(self, name)!r}")
        inputs = self.inputs.items() if isinstance(self.inputs, Mapping) else self.inputs
        object.__setattr__(self, "inputs", tuple(sorted((str(k), str(v)) for k, v in inputs)))

    @property
    def digest(self) -> str:
        """Hash of the whole record: what an artefact's readers compare."""
        return config_hash(self.to_json())

    def derived(self, kind: str, **inputs: Any) -> "Provenance":
        """The record of an artefact made from this one's data with `inputs` (values hashed unless str)."""
        return Provenance(kind, self.data, self.data_hash,
                          tuple((k, v if isinstance(v, str) else config_hash(v)) for k, v in inputs.items()))

    def to_json(self) -> dict:
        return {"version": self.version, "kind": self.kind, "data": self.data, "data_hash": self.data_hash,
                "inputs": dict(self.inputs)}

    @staticmethod
    def from_json(d: Any, where: str) -> "Provenance":
        if not isinstance(d, Mapping):
            raise DataError(f"{where}: field 'provenance' must be an object, got {type(d).__name__}")
        if d.get("version") != PROVENANCE_VERSION:
            raise DataError(f"{where}: field 'provenance.version' is {d.get('version')!r}, "
                            f"expected {PROVENANCE_VERSION}")
        inputs = d.get("inputs", {})
        if not isinstance(inputs, Mapping):
            raise DataError(f"{where}: field 'provenance.inputs' must be an object, got {type(inputs).__name__}")
        try:
            return Provenance(str(d["kind"]), str(d["data"]), str(d["data_hash"]), tuple(inputs.items()))
        except KeyError as e:
            raise DataError(f"{where}: field 'provenance' has no {e.args[0]!r}") from None
        except ValueError as e:
            raise DataError(f"{where}: field 'provenance': {e}") from None

    def describe(self) -> str:
        return f"{self.kind} of {self.data} (data hash {self.data_hash}, record {self.digest})"


def optional(d: Mapping, where: str, key: str = "provenance") -> Provenance | None:
    """The record under `key` of an index, None for an artefact written before records existed."""
    return Provenance.from_json(d[key], where) if isinstance(d, Mapping) and key in d else None


def check_data(found: Provenance, expected: Provenance, where: str) -> None:
    """ProvenanceError unless `found` was built from the data `expected` names (same data hash)."""
    if found.data_hash != expected.data_hash:
        raise ProvenanceError(
            f"{where}: built from {found.data} (data hash {found.data_hash}), but this run reads {expected.data} "
            f"(data hash {expected.data_hash}); use the {found.kind} made from this data"
        )


def check(found: Provenance, expected: Provenance, where: str) -> None:
    """ProvenanceError unless `found` equals `expected` (same data and every input); names both records' hashes."""
    check_data(found, expected, where)
    if found == expected:
        return
    a, b = dict(found.inputs), dict(expected.inputs)
    diff = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
    shown = "; ".join(f"{k}: {a.get(k, '-')} vs {b.get(k, '-')}" for k in diff[:6])
    raise ProvenanceError(
        f"{where}: a {found.kind} built from other inputs (record {found.digest}, expected {expected.digest}"
        f"{'; ' + shown if shown else ''}; kind {found.kind} vs {expected.kind}). Its folder's key collides with "
        "this run's: remove it to rebuild it"
    )
