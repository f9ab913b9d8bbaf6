"""The rooms of docs/design.md's layout table import only what the table allows (one-way data flow)."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
IMPORT = re.compile(r"^\s*(?:from|import)\s+([\w.]+)", re.M)

# room -> (packages it must not import, exceptions inside them)
RULES = {
    "engine/kernels": (("mapping",), ("mapping.conventions",)),
    "engine/recon": (("mapping",), ("mapping.conventions", "mapping.geometry", "mapping.data.checkpoint")),
    "engine/sim": (("mapping.train", "mapping.labels"), ()),
    "mapping/data": (("mapping.labels", "mapping.train"), ()),
    "mapping/semantics": (("mapping.labels", "mapping.train"), ()),
    "mapping/labels": (("mapping.train",), ()),
    "mapping/eval": (("mapping.train", "mapping.report"), ()),
    "mapping/model": (("mapping.labels", "mapping.train"), ()),
    "mapping/train": (("mapping.report",), ()),
}


def _within(module: str, packages) -> bool:
    return any(module == p or module.startswith(p + ".") for p in packages)


def violations(room: str, banned, allowed) -> list[str]:
    out = []
    for path in sorted((ROOT / room).rglob("*.py")):
        for module in IMPORT.findall(path.read_text()):
            if _within(module, banned) and not _within(module, allowed):
                out.append(f"{path.relative_to(ROOT)} imports {module}")
    return out


@pytest.mark.parametrize("room", sorted(RULES))
def test_room_imports_only_what_the_layout_allows(room):
    assert not violations(room, *RULES[room])


def test_the_check_sees_a_forbidden_import(tmp_path, monkeypatch):
    (tmp_path / "engine" / "kernels").mkdir(parents=True)
    (tmp_path / "engine" / "kernels" / "bad.py").write_text("import torch\n    from mapping.train.trainer import Trainer\n")
    monkeypatch.setattr(f"{__name__}.ROOT", tmp_path)
    assert violations("engine/kernels", *RULES["engine/kernels"]) == ["engine/kernels/bad.py imports mapping.train.trainer"]
