"""Semi-supervised training (paper Sec. 4.4, Fig. 7): pre-train on pseudo-labels, fine-tune on a fraction of GT.

`+exp=semisup` fine-tunes on the GT of a subset of the training trips (data.gt_fraction,
mapping.train.subset) starting from the weights of a pre-trained model:
- train.init_from names a checkpoint: its model weights are loaded (`load_pretrained_weights`);
  the optimiser, LR schedule, step counters and RNG start fresh;
- train.init_from empty: scripts/train.py first composes the pre-training experiment
  (`semisup.pretrain_exp`, by default +exp=multitrip) with the overrides `pretrain_overrides`
  keeps, reuses its run when train.log_dir holds a finished one with the same config
  (`reusable_checkpoint`), else trains it in the same process, then fine-tunes from its
  last checkpoint.

Which command-line overrides reach the pre-training: every one outside the groups that
make up a training recipe (data, train, assign), the experiment selection, semisup and
hydra; i.e. the world, model, recon / segmenter / post (how labels are made), data_root,
device, seed. The pre-training recipe is the pre-training experiment's own, plus
semisup.pretrain_overrides.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from mapping.data.checkpoint import load_checkpoint
from mapping.data.io import read_json

RECIPE_GROUPS = ("data", "train", "assign", "semisup", "exp", "hydra")  # not forwarded to the pre-training
# config keys that do not change what a run learns: a finished run differing only here is reused
NEUTRAL_KEYS = (
    "train.log_every", "train.eval_every", "train.checkpoint_every", "train.resume", "train.eval_batch_size",
    "train.eval_figures", "train.progress", "data.num_workers", "threads", "resolved.",
    # how batches reach the model and how it is run, not what it learns (mapping.train.device_data, accelerate)
    "train.data_path", "train.device_data_gb", "train.cuda_graphs", "train.compile",
)  # fmt: skip
# ... and keys that may change when a run is resumed in its folder (train.resume): where the data root and the run
# folder are (their content is checked by provenance and the folder itself), and the max_steps stop
RESUME_NEUTRAL_KEYS = (*NEUTRAL_KEYS, "train.max_steps", "train.log_dir", "data_root")


@dataclass(frozen=True)
class SemisupConfig:
    """Schema of the `semisup` node (+exp=semisup): how the pre-trained weights are obtained."""

    pretrain_exp: tuple[str, ...] = ("multitrip",)  # composed as +exp=[...] for the pre-training run
    pretrain_overrides: tuple[str, ...] = ()  # further overrides of the pre-training run only

    def __post_init__(self) -> None:
        for name in ("pretrain_exp", "pretrain_overrides"):
            value = getattr(self, name)
            if isinstance(value, str):  # a single name given on the command line
                value = (value,)
            object.__setattr__(self, name, tuple(value))
        if not self.pretrain_exp or not all(isinstance(e, str) and e for e in self.pretrain_exp):
            raise ValueError(f"semisup.pretrain_exp must name at least one experiment, got {list(self.pretrain_exp)}")
        if "semisup" in self.pretrain_exp:
            raise ValueError("semisup.pretrain_exp must not contain 'semisup' (it would pre-train itself)")


def override_key(override: str) -> str:
    """The dotted key (or group) an override sets: '+exp=gt' -> 'exp', 'train.lr=1' -> 'train.lr'."""
    key = override.split("=", 1)[0].lstrip("+~")
    return key.split("@", 1)[0]


def pretrain_overrides(task_overrides: Sequence[str], cfg: SemisupConfig) -> list[str]:
    """Overrides of the pre-training run: the experiment, the forwarded task overrides, pretrain_overrides."""
    forwarded = [o for o in task_overrides if override_key(o).split(".", 1)[0].split("/", 1)[0] not in RECIPE_GROUPS]
    exp = cfg.pretrain_exp[0] if len(cfg.pretrain_exp) == 1 else "[" + ",".join(cfg.pretrain_exp) + "]"
    return [f"+exp={exp}", *forwarded, *cfg.pretrain_overrides]


def flatten_config(d: Mapping, prefix: str = "") -> dict:
    """Nested config mapping -> {dotted key: leaf value}."""
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        out.update(flatten_config(v, f"{key}.") if isinstance(v, Mapping) else {key: v})
    return out


def config_differences(old: Mapping, new: Mapping, neutral: Sequence[str] = NEUTRAL_KEYS) -> list[str]:
    """Dotted keys both configs hold with different values, leaving out keys that start with one of `neutral`.

    A key only one side holds is a schema field added (with its default) or removed since the
    older run, not a change of that run's recipe.
    """
    a, b = flatten_config(old), flatten_config(new)
    keys = (k for k in a.keys() & b.keys() if not any(k == n or (n.endswith(".") and k.startswith(n)) for n in neutral))
    return sorted(k for k in keys if a[k] != b[k])


def reusable_checkpoint(log_dir: str | Path, config: Mapping) -> Path | None:
    """The last checkpoint of the finished run in log_dir made with `config`; None when no run finished there.

    A finished run (report.json) of another config is an error: fine-tuning from it would
    silently start from weights of a different recipe.
    """
    log_dir = Path(log_dir)
    report = log_dir / "report.json"
    if not report.is_file():
        return None
    changed = config_differences(read_json(report).get("config") or {}, config)
    if changed:
        shown = ", ".join(changed[:8]) + (" ..." if len(changed) > 8 else "")
        raise ValueError(
            f"semisup: the pre-training folder {log_dir} holds a finished run of another config ({shown}); "
            "pass train.init_from=<checkpoint>, or semisup.pretrain_overrides=[train.name=<new name>] to train anew"
        )
    ckpt = log_dir / "checkpoints" / "last.pt"
    if not ckpt.is_file():
        raise ValueError(f"semisup: {report} exists but {ckpt} does not (checkpoints deleted?)")
    return ckpt


def checkpoint_steps(path: str | Path, name: str = "train.extend_by_steps_of") -> int:
    """The optimiser steps a Trainer checkpoint had taken (its state.step)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{name}: no checkpoint file at {path}")
    ckpt = load_checkpoint(path, name)
    state = ckpt.get("state") if isinstance(ckpt, Mapping) else None
    step = state.get("step") if isinstance(state, Mapping) else None
    if not isinstance(step, int) or step < 0:
        raise ValueError(f"{name}: {path} is not a training checkpoint with a step count (state.step)")
    return step


def load_pretrained_weights(model: nn.Module, path: str | Path, name: str = "train.init_from") -> dict:
    """Load a checkpoint's model weights into `model` (strict: same keys and shapes); returns its saved config.

    Accepts a Trainer checkpoint (a dict with "model") or a bare state_dict.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{name}: no checkpoint file at {path}")
    ckpt = load_checkpoint(path, name)
    state = ckpt["model"] if isinstance(ckpt, Mapping) and "model" in ckpt else ckpt
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{name}: {path} holds neither a training checkpoint nor a state_dict of tensors")
    check_fits(model, state, path, name)
    model.load_state_dict(state)
    return dict(ckpt.get("config") or {}) if isinstance(ckpt, Mapping) else {}


def check_fits(model: nn.Module, state: Mapping, path: str | Path, name: str) -> None:
    """ValueError naming the file and the mismatches unless `state` has exactly the model's keys and shapes."""
    own = model.state_dict()
    missing = sorted(own.keys() - state.keys())
    unexpected = sorted(state.keys() - own.keys())
    shapes = [f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(v.shape)}"
              for k, v in own.items() if k in state and state[k].shape != v.shape]  # fmt: skip
    if missing or unexpected or shapes:
        parts = [f"{len(shapes)} shape mismatch(es): " + "; ".join(shapes[:5])] if shapes else []
        parts += [f"{len(missing)} missing: {', '.join(missing[:5])}"] if missing else []
        parts += [f"{len(unexpected)} unexpected: {', '.join(unexpected[:5])}"] if unexpected else []
        raise ValueError(f"{name}: {path} does not fit the model ({'; '.join(parts)}); "
                         "was it trained with another model config?")
