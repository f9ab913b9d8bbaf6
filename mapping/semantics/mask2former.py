"""Mask2Former (Mapillary Vistas v2 or v1.2) through Hugging Face `transformers` (the `m2f` extra).

- Model: Mask2FormerForUniversalSegmentation and its image processor, from a hub id or a
  local folder (config.json, weights, preprocessor_config.json). The processor's config
  decides the input resolution and normalisation; semantic maps come from its
  post_process_semantic_segmentation at the image's own size.
- Labels: the model's own id2label names choose the label set (match_vistas): Vistas v2
  (mapping.semantics.taxonomy; full names or unique last parts, case- and
  space-insensitive) or else Vistas v1.2 (mapping.semantics.vistas_v12: names, the readable
  names of the hub's checkpoints such as facebook/mask2former-swin-large-mapillary-vistas-semantic,
  or unique last parts); a model with neither is refused, naming both. Generic LABEL_i
  names must be 123 (v2) or 65 / 66 (v1.2) classes in Vistas order. The output is v2 fine
  ids (a v1.2 class becomes its v2 counterpart), remapped to the 6 road classes by
  taxonomy.remap_to_road downstream, as for every segmenter.
- Batching: images are grouped by size (padding would change the features), run in
  batches of batch_size under torch.inference_mode, with a tqdm progress bar.
- Cache: ``<cache_dir>/<model slug>-<fingerprint>/<image path>.png`` (uint8 fine ids).
  The fingerprint hashes the model id and revision, and for a local folder its
  config.json and weight file sizes; the image path is SegmentRequest.image_path (or
  the request key). A cached file of the wrong size is recomputed.
"""

from __future__ import annotations

import hashlib
import logging
import re
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mapping.data.io import DataError, read_image, write_image
from mapping.semantics.label_dir import label_relpath
from mapping.semantics.segmenters import SegmenterConfig, SegmentRequest
from mapping.semantics.taxonomy import NUM_FINE_CLASSES, fine_id
from mapping.semantics.vistas_v12 import NUM_V12_CLASSES, NUM_V12_TRAINED, V12_TO_V2, v12_id

log = logging.getLogger(__name__)
_GENERIC = re.compile(r"^LABEL_\d+$")
_SAFE = re.compile(r"[^A-Za-z0-9_.\-]+")


def _v2_id(name: str) -> int:
    for cand in (name, name.strip().lower().replace(" ", "-")):
        try:
            return fine_id(cand)
        except KeyError:
            continue
    raise KeyError(name)


def _match(names: list[str], lookup) -> tuple[list[int], list[str]]:
    ids, unknown = [], []
    for n in names:
        try:
            ids.append(lookup(n))
        except KeyError:
            unknown.append(n)
    return ids, unknown


def match_vistas(id2label: dict) -> tuple[str, np.ndarray]:
    """The label set of a model's id2label ("vistas-v2" or "vistas-v1.2") and its (num_labels,) uint8
    LUT: model class id -> Vistas v2 fine id (v1.2 classes become their v2 counterparts).

    Named classes: every name must be a v2 label (full name or unique last part), else every name a
    v1.2 label (name, readable name as in transformers' checkpoints, or unique last part). Generic
    LABEL_i names: 123 classes are v2 in Vistas order, 65 (or 66 with unlabeled) v1.2 in its order.
    """
    ids = sorted(int(k) for k in id2label)
    if ids != list(range(len(ids))):
        raise ValueError(f"model id2label must cover 0..{len(ids) - 1}, got ids {ids[:5]}...")
    names = [str(id2label[i] if i in id2label else id2label[str(i)]) for i in ids]
    if all(_GENERIC.match(n) for n in names):
        if len(names) == NUM_FINE_CLASSES:
            return "vistas-v2", np.arange(len(names), dtype=np.uint8)
        if len(names) in (NUM_V12_TRAINED, NUM_V12_CLASSES):
            return "vistas-v1.2", V12_TO_V2[: len(names)].copy()
        raise ValueError(f"model has {len(names)} unnamed classes; unnamed classes must be the {NUM_FINE_CLASSES} "
                         f"Vistas v2 ones or the {NUM_V12_TRAINED} (+ unlabeled) Vistas v1.2 ones, in Vistas order")
    v2, not_v2 = _match(names, _v2_id)
    if not not_v2:
        return "vistas-v2", np.asarray(v2, dtype=np.uint8)
    v12, not_v12 = _match(names, v12_id)
    if not not_v12:
        return "vistas-v1.2", V12_TO_V2[v12]
    raise ValueError(f"model classes are neither Mapillary Vistas v2 ({NUM_FINE_CLASSES} classes) nor Vistas v1.2 "
                     f"({NUM_V12_TRAINED} classes) labels: {len(not_v2)} are not v2 labels, e.g. {not_v2[:4]}, and "
                     f"{len(not_v12)} not v1.2 labels, e.g. {not_v12[:4]}")


def vistas_lut(id2label: dict) -> np.ndarray:
    """(num_labels,) uint8: model class id -> Vistas v2 fine id (match_vistas)."""
    return match_vistas(id2label)[1]


def model_fingerprint(model: str, revision: str = "") -> str:
    h = hashlib.sha256(f"{model}@{revision}".encode())
    local = Path(model)
    if local.is_dir():
        cfg = local / "config.json"
        h.update(cfg.read_bytes() if cfg.is_file() else b"")
        for w in sorted(list(local.glob("*.safetensors")) + list(local.glob("*.bin"))):
            h.update(f"{w.name}:{w.stat().st_size}".encode())
    slug = _SAFE.sub("_", model.rstrip("/").split("/")[-1])[:48] or "model"
    return f"{slug}-{h.hexdigest()[:12]}"


def _processor_class():
    import transformers

    # transformers 5 names the numpy/PIL processor ...Pil (the default one needs torchvision); 4.x has only one
    return getattr(transformers, "Mask2FormerImageProcessorPil", None) or transformers.Mask2FormerImageProcessor


class Mask2FormerSegmenter:
    name = "mask2former"

    def __init__(self, cfg: SegmenterConfig):
        try:
            import torch
            from transformers import Mask2FormerForUniversalSegmentation
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError("Mask2Former needs transformers: pip install -e '.[m2f]'") from e
        self.cfg = cfg
        kw = {"revision": cfg.revision} if cfg.revision else {}
        try:
            self.processor = _processor_class().from_pretrained(cfg.model, **kw)
            self.model = Mask2FormerForUniversalSegmentation.from_pretrained(cfg.model, **kw)
        except OSError as e:
            raise DataError(f"segmenter.model: cannot load Mask2Former {cfg.model!r} ({e})") from e
        self.device = torch.device("cuda" if cfg.device == "auto" and torch.cuda.is_available() else ("cpu" if cfg.device == "auto" else cfg.device))
        self.dtype = torch.float16 if cfg.half and self.device.type == "cuda" else torch.float32
        self.model.to(self.device, self.dtype).eval()
        self.label_set, self.lut = match_vistas(self.model.config.id2label)
        log.info("segmenter %s: %d %s classes, remapped to Vistas v2 ids", cfg.model, len(self.lut), self.label_set)
        self.cache = Path(cfg.cache_dir) / model_fingerprint(cfg.model, cfg.revision) if cfg.cache_dir else None

    def cache_path(self, request: SegmentRequest) -> Path | None:
        if self.cache is None:
            return None
        if request.image_path is not None:
            return self.cache / label_relpath(request.image_path)
        return self.cache / "_keys" / f"{_SAFE.sub('_', request.key)}.png"

    def _cached(self, request: SegmentRequest) -> np.ndarray | None:
        path = self.cache_path(request)
        if path is None or not path.is_file():
            return None
        try:
            label = read_image(path, rgb=False)
        except DataError:
            return None  # a damaged cache entry is recomputed
        return label if label.dtype == np.uint8 and label.shape == request.rgb.shape[:2] else None

    def segment(self, request: SegmentRequest) -> np.ndarray:
        return self.segment_batch([request])[0]

    def segment_batch(self, requests: list[SegmentRequest]) -> list[np.ndarray]:
        """Fine labels (H, W) uint8 of every request, in order."""
        for r in requests:
            rgb = np.asarray(r.rgb)
            if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
                raise ValueError(f"rgb of {r.key!r} must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
        out: list[np.ndarray | None] = [self._cached(r) for r in requests]
        todo = [i for i, o in enumerate(out) if o is None]
        by_size: dict[tuple[int, int], list[int]] = {}
        for i in todo:
            by_size.setdefault(requests[i].rgb.shape[:2], []).append(i)
        bs = self.cfg.batch_size
        with tqdm(total=len(todo), desc="mask2former", unit="img", disable=not self.cfg.progress or not todo) as bar:
            for idx in by_size.values():
                for k in range(0, len(idx), bs):
                    chunk = idx[k : k + bs]
                    for i, label in zip(chunk, self._infer([requests[i].rgb for i in chunk])):
                        out[i] = label
                        path = self.cache_path(requests[i])
                        if path is not None:
                            write_image(path, label)
                    bar.update(len(chunk))
        return out  # type: ignore[return-value]

    def _infer(self, images: list[np.ndarray]) -> list[np.ndarray]:
        import torch

        inputs = self.processor(images=list(images), return_tensors="pt")
        pixel_values = inputs["pixel_values"].to(self.device, self.dtype)
        pixel_mask = inputs.get("pixel_mask")
        with torch.inference_mode():
            outputs = self.model(pixel_values=pixel_values, pixel_mask=None if pixel_mask is None else pixel_mask.to(self.device))
            maps = self.processor.post_process_semantic_segmentation(outputs, target_sizes=[im.shape[:2] for im in images])
        return [self.lut[m.to("cpu").numpy()] for m in maps]
