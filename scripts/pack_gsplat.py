"""Pack the sources of gsplat's 2DGS rasteriser for a build on the GPU machine (scripts/bench_gsplat.py).

The GPU machine has no network and takes at most 64 MiB of working tree per call, most of it
the warp bundle; gsplat's PyPI wheel (pure Python + CUDA sources compiled on first use) is
6.5 MB, its glm copy alone 3.3 MB. This keeps only what the 2DGS forward + backward needs:
the C++ host wrappers and the pybind module (gsplat/cuda/ext.cpp, csrc/*.cpp, include/), the
four CUDA files of the 2DGS path (fused projection, tile intersection, rasteriser forward
and backward) and the glm headers those include (followed include by include), as one xz
archive with a manifest (file list, sha256 of the wheel). The other CUDA files are left out:
their launch functions stay unresolved in the built module and are never called.

    pip download gsplat==1.5.3 --no-deps -d /tmp/gsplat && \\
        PYTHONPATH=. python scripts/pack_gsplat.py /tmp/gsplat/gsplat-1.5.3-py3-none-any.whl --out .gsplat

The output folder must be ignored by git (gsplat's code is never committed here) and carried
into the GPU call beside the warp bundle.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import re
import tarfile
import zipfile
from pathlib import Path, PurePosixPath

CUDA = "gsplat/cuda"
KERNELS = ("Projection2DGSFused.cu", "IntersectTile.cu", "RasterizeToPixels2DGSFwd.cu",
           "RasterizeToPixels2DGSBwd.cu")
GLM = f"{CUDA}/csrc/third_party/glm"
_INCLUDE = re.compile(r'^\s*#\s*include\s*[<"]([^>"]+)[>"]', re.M)


def _glm_closure(wheel: zipfile.ZipFile, start: set[str]) -> set[str]:
    """Every glm header reachable from the includes of the files `start` (paths inside the wheel)."""
    names = set(wheel.namelist())
    text = lambda p: wheel.read(p).decode("utf-8", "replace")  # noqa: E731
    todo = [(PurePosixPath(p).parent, inc) for p in start for inc in _INCLUDE.findall(text(p))]
    seen: set[str] = set()
    while todo:
        here, inc = todo.pop()
        for cand in (PurePosixPath(GLM) / inc, here / inc):  # <glm/...> from the include path, or relative
            path = str(PurePosixPath(*_normalise(cand.parts)))
            if path in names and path.startswith(GLM):
                if path not in seen:
                    seen.add(path)
                    todo.extend((PurePosixPath(path).parent, i) for i in _INCLUDE.findall(text(path)))
                break
    return seen


def _normalise(parts):
    out = []
    for p in parts:
        if p == "..":
            out.pop()
        elif p != ".":
            out.append(p)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("wheel", help="gsplat-*.whl from pip download gsplat --no-deps")
    ap.add_argument("--out", default=".gsplat", help="folder for gsplat_2dgs.tar.xz and manifest.json")
    args = ap.parse_args()
    wheel = Path(args.wheel)
    zf = zipfile.ZipFile(wheel)
    names = set(zf.namelist())
    keep = {f"{CUDA}/ext.cpp"}
    keep |= {n for n in names if n.startswith(f"{CUDA}/include/")}
    keep |= {n for n in names if n.startswith(f"{CUDA}/csrc/") and "/third_party/" not in n
             and n.endswith((".cpp", ".h", ".cuh"))}
    keep |= {f"{CUDA}/csrc/{k}" for k in KERNELS}
    missing = sorted(k for k in keep if k not in names)
    if missing:
        raise SystemExit(f"{wheel}: not the expected gsplat layout, missing {missing}")
    keep |= _glm_closure(zf, keep)
    keep |= {f"{GLM}/copying.txt"} & names  # glm's licence travels with its headers
    version = next((n for n in names if n.endswith(".dist-info/METADATA")), None)
    meta = zf.read(version).decode() if version else ""
    ver = re.search(r"^Version: (.+)$", meta, re.M)
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:xz", preset=9) as tar:
        for name in sorted(keep):
            data = zf.read(name)
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "gsplat_2dgs.tar.xz").write_bytes(buf.getvalue())
    manifest = {"gsplat_version": ver.group(1).strip() if ver else None, "wheel": wheel.name,
                "wheel_sha256": hashlib.sha256(wheel.read_bytes()).hexdigest(), "kernels": list(KERNELS),
                "files": sorted(keep), "archive_bytes": len(buf.getvalue())}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    print(f"{out / 'gsplat_2dgs.tar.xz'}: {len(keep)} files, {len(buf.getvalue()) / 2**20:.2f} MiB "
          f"(gsplat {manifest['gsplat_version']})")


if __name__ == "__main__":
    main()
