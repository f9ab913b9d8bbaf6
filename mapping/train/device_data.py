"""The training set resident on the device: batches gathered and augmented there (train.data_path=device).

The loader path decodes every sample's PNGs, builds its targets and augments its images on
the host in every epoch, then copies the batch over. Here each sample is built once, without
augmentation, by the dataset itself (MapDataset.item), and kept on the device: uint8 images,
targets and masks (bool / int16 where the loader has float 0/1 or int64). A step then
gathers its samples by index and applies the photometric augmentation on the device
(augment.apply_photometric_torch) with the draws the loader would have made
(MapDataset.photometric_draws: the same generator, seeded by seed, epoch and index), so the
batch equals the loader's for the same seed and sampler except:
- an image pixel may differ by 1 (of 255) where the HSV conversion's float rounding falls on
  the other side of the uint8 truncation (about 4e-5 of the pixels in the tests);
- labels are padded to the training set's largest label count instead of the batch's (the
  padding rows are class -1, points 0, which every consumer ignores), so the shapes are
  static: one shape for every full batch, which CUDA graphs need.
The sample order is the sampler's (DistributedSampler: the loader's order). What only a
host can do per epoch, a random geometric augmentation (data.augment.resize_jitter > 0),
is not supported: `unsupported` says why, and the trainer keeps the loader then.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sized

import numpy as np
import torch

from mapping.train import augment as aug
from mapping.train.config import TrainConfig
from mapping.train.dataset import Batch, MapDataset, padded_labels

log = logging.getLogger("mapping.train")

# per-sample arrays the loader stacks, and the dtype they are kept in on the device (converted back per batch)
_KEEP = {
    "intrinsics": None, "cam_to_ego": None, "img_aug": None, "bev_seg": torch.bool, "bev_seg_valid": None,
    "bev_mask": None, "pv_seg": torch.bool, "pv_valid": None, "depth": torch.int16, "coverage": None,
}  # fmt: skip
_BACK = {"bev_seg": torch.float32, "pv_seg": torch.float32, "depth": torch.int64}


def unsupported(dataset: MapDataset) -> str | None:
    """Why the device path cannot serve this training set (None: it can)."""
    a = dataset.cfg.augment
    if a.enabled and a.resize_jitter > 0:
        return f"data.augment.resize_jitter={a.resize_jitter} draws a new geometry per sample and epoch"
    return None


def estimated_bytes(dataset: MapDataset) -> int:
    """Device memory the training set would take (from its first sample)."""
    item = dataset.item(0, None)
    per = item["images"].nbytes + sum(np.asarray(item[k]).size * (np.dtype(np.int16).itemsize if k == "depth" else
                                                                   np.asarray(item[k]).itemsize) for k in _KEEP)  # fmt: skip
    per += 8 * item["label_points"].size
    return int(per * len(dataset))


class DeviceData(Sized):
    """Batches of `dataset` in `sampler` order, built on `device` (see the module docstring)."""

    def __init__(self, dataset: MapDataset, batch_size: int, sampler, device: torch.device | str):
        reason = unsupported(dataset)
        if reason is not None:
            raise ValueError(f"train.data_path=device: {reason}; use train.data_path=loader")
        self.dataset, self.batch_size, self.sampler = dataset, int(batch_size), sampler
        self.device = torch.device(device)
        items = [dataset.item(i, None) for i in range(len(dataset))]
        self.tokens = tuple(str(it["token"]) for it in items)
        classes, points = padded_labels(items)  # to the set's largest count: one shape for every batch
        put = lambda a, dt=None: torch.from_numpy(np.ascontiguousarray(a)).to(self.device, dt)  # noqa: E731
        self.images = put(np.stack([it["images"] for it in items]))  # (S, N, H, W, 3) uint8
        self.arrays = {k: put(np.stack([it[k] for it in items]), dt) for k, dt in _KEEP.items()}
        self.label_classes, self.label_points = put(classes), put(points)

    def __len__(self) -> int:
        return -(-len(self.sampler) // self.batch_size)

    def __iter__(self) -> Iterator[Batch]:
        order = list(iter(self.sampler))
        for lo in range(0, len(order), self.batch_size):
            yield self.batch(order[lo : lo + self.batch_size])

    def batch(self, indices: list[int]) -> Batch:
        """The Batch of these samples (their photometric draws of the dataset's current epoch)."""
        dev = self.device
        at = torch.tensor(indices, dtype=torch.long)
        at = (at.pin_memory() if dev.type == "cuda" else at).to(dev, non_blocking=True)
        images = self.images[at]  # (B, N, H, W, 3)
        b, n = images.shape[:2]
        draws = [self.dataset.photometric_draws(i) for i in indices]
        if draws[0] is not None:
            rows = torch.tensor([d.as_row() for per_sample in draws for d in per_sample], dtype=torch.float32)
            rows = (rows.pin_memory() if dev.type == "cuda" else rows).to(dev, non_blocking=True)
            images = aug.apply_photometric_torch(images.flatten(0, 1), rows).view(images.shape)
        arrays = {k: v[at] for k, v in self.arrays.items()}
        arrays = {k: v.to(_BACK[k]) if k in _BACK else v for k, v in arrays.items()}
        return Batch(
            tokens=tuple(self.tokens[i] for i in indices),
            images=images.permute(0, 1, 4, 2, 3).float().div_(255.0),
            label_classes=self.label_classes[at],
            label_points=self.label_points[at],
            **arrays,
        )


def data_path(cfg: TrainConfig, dataset: MapDataset, device: torch.device | str) -> str:
    """train.data_path resolved to "device" or "loader" (auto: device on CUDA when supported and it fits)."""
    if cfg.data_path == "loader":
        return "loader"
    reason = unsupported(dataset)
    if cfg.data_path == "device":
        if reason is not None:
            raise ValueError(f"train.data_path=device: {reason}; use train.data_path=loader")
        return "device"
    if torch.device(device).type != "cuda" or reason is not None:
        return "loader"
    need = estimated_bytes(dataset)
    if need > cfg.device_data_gb * 2**30:
        log.info("train.data_path=auto: the training set needs %.1f GiB on the device (> train.device_data_gb "
                 "%.1f): loader", need / 2**30, cfg.device_data_gb)  # fmt: skip
        return "loader"
    return "device"
