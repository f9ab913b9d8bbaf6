"""A label store (complete or partly built) as one small archive, and back: how stores travel between machines.

A store's <token>.npz files keep their observed masks as one byte per pixel, deflated: ~7 KB a
keyframe at 1200 x 600, ~12 MB for the 1764 keyframes of world=bench, too close to what one
file leaving a GPU job may weigh (16 MiB). The archive (tar, xz-compressed) instead holds

    manifest.json   version, the store folder's path (relative to the data root when packed with
                    relative_to, else its name), grid shape, tokens in order, per token its
                    element count and coverage
    labels.npz      uncompressed: classes (E,) int64, lengths (E,) int64, points (P, 2) float64,
                    masks (K, ceil(H W / 8)) uint8 (np.packbits, row-major), of every token in order
    files/...       every other file of the store as it is (index.json, groups/*.json, ...)

and xz (preset 1: faster than 6 and smaller on these masks) over the packed masks of a whole
store comes to ~0.8-1.4 KB a keyframe (the default world's single-trip store: 1.4 KB with its
group markers). `unpack_store` writes the labels back with mapping.labels.store.write_label
(the same arrays, so readers see the same labels) and index.json last, so an unpacked store is
complete exactly when the packed one was; an interrupted unpack leaves no index, and the label
pipeline resumes the store as it would after a crash.
"""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import numpy as np

from mapping.conventions import BevGrid, pseudo_label_grid
from mapping.data.io import DataError, atomic_file, atomic_write_bytes, read_json
from mapping.data.records import MapElement, VectorMap
from mapping.labels.post import PseudoLabel
from mapping.labels.store import read_label, write_label

ARCHIVE_VERSION = 1
INDEX = "index.json"


def _grid(root: Path) -> BevGrid:
    """The store's grid: index.json's, else the pseudo-label grid (a store being built has no index yet)."""
    if (root / INDEX).is_file():
        g = read_json(root / INDEX)["grid"]
        return BevGrid(tuple(g["x_range"]), tuple(g["y_range"]), float(g["resolution"]))
    return pseudo_label_grid()


def _add_bytes(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.mode = 0o644
    tar.addfile(info, io.BytesIO(data))


def pack_store(root: str | Path, archive: str | Path, relative_to: str | Path | None = None) -> dict:
    """Write `archive` (.tar.xz) from the store folder `root`; returns the manifest. With relative_to
    (the data root) the archive records the store's path under it, and unpacks to the same place."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: no label store folder to pack")
    grid = _grid(root)
    tokens = sorted(p.stem for p in root.glob("*.npz"))
    classes, lengths, points, masks, counts, coverage = [], [], [], [], [], []
    for t in tokens:
        label = read_label(root / f"{t}.npz", grid)
        els = label.vectors.elements
        classes += [int(e.cls) for e in els]
        lengths += [len(e.points) for e in els]
        points += [np.asarray(e.points, np.float64) for e in els]
        masks.append(np.packbits(label.mask.reshape(-1)))
        counts.append(len(els))
        coverage.append(float(label.coverage))
    others = sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file() and p.suffix != ".npz")
    path = root.absolute().relative_to(Path(relative_to).absolute()).as_posix() if relative_to else root.name
    manifest = {"version": ARCHIVE_VERSION, "store": path, "grid_shape": list(grid.shape), "tokens": tokens,
                "elements": counts, "coverage": coverage, "files": others}  # fmt: skip
    buf = io.BytesIO()
    np.savez(buf, classes=np.array(classes, np.int64), lengths=np.array(lengths, np.int64),
             points=np.concatenate(points) if points else np.zeros((0, 2)),
             masks=np.stack(masks) if masks else np.zeros((0, (grid.height * grid.width + 7) // 8), np.uint8))  # fmt: skip
    with atomic_file(archive) as f:
        with tarfile.open(fileobj=f, mode="w:xz", preset=1) as tar:
            _add_bytes(tar, "manifest.json", json.dumps(manifest).encode())
            _add_bytes(tar, "labels.npz", buf.getvalue())
            for rel in others:
                _add_bytes(tar, f"files/{rel}", (root / rel).read_bytes())
    return manifest


def _member(tar: tarfile.TarFile, name: str, where: str) -> bytes:
    try:
        return tar.extractfile(name).read()
    except (KeyError, AttributeError) as e:
        raise DataError(f"{where}: no {name} in the archive") from e


def unpack_store(archive: str | Path, parent: str | Path) -> Path:
    """Recreate the store under parent/<store path> (parent: the data root for an archive packed relative to
    it); files already there are kept. Returns the store folder."""
    archive, where = Path(archive), str(archive)
    try:
        tar = tarfile.open(archive, "r:*")
    except (tarfile.TarError, OSError) as e:
        raise DataError(f"{where}: not a readable label store archive ({e})") from e
    with tar:
        manifest = json.loads(_member(tar, "manifest.json", where))
        if manifest.get("version") != ARCHIVE_VERSION:
            raise DataError(f"{where}: manifest version {manifest.get('version')!r}, expected {ARCHIVE_VERSION}")
        name = Path(str(manifest["store"]))
        if name.is_absolute() or ".." in name.parts or not name.parts:
            raise DataError(f"{where}: manifest field 'store' must be a relative folder path, got {str(name)!r}")
        root = Path(parent) / name
        root.mkdir(parents=True, exist_ok=True)
        with np.load(io.BytesIO(_member(tar, "labels.npz", where)), allow_pickle=False) as npz:
            data = {k: npz[k] for k in npz.files}
        h, w = manifest["grid_shape"]
        grid = _grid_of_shape(h, w)
        pieces = np.split(data["points"], np.cumsum(data["lengths"])[:-1]) if len(data["lengths"]) else []
        e = 0
        for k, token in enumerate(manifest["tokens"]):
            n = int(manifest["elements"][k])
            els = tuple(MapElement(int(c), p.copy()) for c, p in zip(data["classes"][e : e + n], pieces[e : e + n]))
            e += n
            mask = np.unpackbits(data["masks"][k], count=h * w).reshape(h, w).astype(bool)
            if not (root / f"{token}.npz").is_file():
                write_label(root, token, PseudoLabel(VectorMap(els), mask, float(manifest["coverage"][k])), grid)
        files = [f for f in manifest["files"] if f != INDEX] + ([INDEX] if INDEX in manifest["files"] else [])
        for rel in files:  # index.json last: the store is complete only once every label is back
            target = root / rel
            if ".." in Path(rel).parts or Path(rel).is_absolute():
                raise DataError(f"{where}: file {rel!r} would leave the store folder")
            if not target.is_file():
                atomic_write_bytes(target, _member(tar, f"files/{rel}", where))
    return root


def _grid_of_shape(h: int, w: int) -> BevGrid:
    """The pseudo-label grid at the resolution that gives an (h, w) mask over the BEV range."""
    base = pseudo_label_grid()
    if base.shape == (h, w):
        return base
    return base.with_resolution((base.x_range[1] - base.x_range[0]) / h)
