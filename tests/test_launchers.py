"""Scale-out paths of docs/scaleout.md: the cluster launcher configs (conf/hydra/launcher/), label
generation through submitit's local executor, the Slurm batch script our configs produce, and
training under torchrun.

Slurm itself is not here: `sbatch` and `srun` are stand-ins on PATH (srun only has to exist for
submitit to pick its Slurm executor; sbatch keeps a copy of the script it is handed and fails,
so nothing is submitted). Ray is not installed by the test extra (an ~80 MB wheel and a
cloudpickle<3 pin): its configs are composed against the plugin's schema where it is present.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from omegaconf import OmegaConf

from mapping.configs import register_configs, to_dataclass
from mapping.data.simulate import simulate_world
from mapping.data.store import WorldStore
from mapping.data.synthetic import WorldConfig
from mapping.labels.store import LabelStore

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
# ours (a site file of docs/scaleout.md, e.g. mysite.yaml, is the user's)
LAUNCHERS = sorted(p.stem for p in (CONF / "hydra" / "launcher").glob("*.yaml")
                   if p.stem.startswith(("slurm_", "ray_")))
# 2 locations (1 train, 1 val) of 2 trips, 2 keyframes each: label shards and DDP ranks each get work
WORLD = ["world=tiny", "world.locations.count=2", "world.locations.val_count=1"]
register_configs()


def _has(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:
        return False


SUBMITIT = _has("hydra_plugins.hydra_submitit_launcher")
RAY = _has("hydra_plugins.hydra_ray_launcher")
needs_submitit = pytest.mark.skipif(
    not SUBMITIT, reason="hydra-submitit-launcher is not installed (it is in the test extra: pip install -e '.[test]')"
)


SLURM_RESOURCES = {  # per job, as docs/scaleout.md states them
    "slurm_gpu": dict(gpus_per_node=1, cpus_per_task=8, mem_gb=64, timeout_min=240, array_parallelism=32),
    "slurm_cpu": dict(gpus_per_node=None, cpus_per_task=4, mem_gb=16, timeout_min=120, array_parallelism=64),
    "slurm_train": dict(gpus_per_node=1, cpus_per_task=16, mem_gb=128, timeout_min=1440, array_parallelism=8),
}


def _launcher(name: str) -> dict:
    """hydra.launcher of the root config with hydra/launcher=name, resolved as the plugin sees it."""
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=[f"hydra/launcher={name}"], return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)  # the launcher's fields refer to hydra.sweep.dir, hydra.job.name
    return OmegaConf.to_container(cfg.hydra.launcher, resolve=True)


def _script(name: str) -> list[str]:
    return [sys.executable, f"scripts/{name}.py"]


def _run(cmd: list[str], env: dict | None = None, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> tuple[Path, WorldStore]:
    """The tiny world simulated once into a data root, so the jobs below only open it."""
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=WORLD)
    root = tmp_path_factory.mktemp("data")
    return root, simulate_world(to_dataclass(cfg.world, WorldConfig), root, device="cpu", progress=False)


# ---------------------------------------------------------------------------- configs


@pytest.mark.parametrize("name", LAUNCHERS)
def test_launcher_config_composes_with_its_plugin(name, monkeypatch):
    """Every file of conf/hydra/launcher extends a plugin launcher and resolves; partitions and
    accounts come from the environment when set, else stay unset (the cluster's defaults)."""
    plugin = {"slurm": SUBMITIT, "ray": RAY}[name.split("_")[0]]
    if not plugin:
        pytest.skip(f"the plugin of hydra/launcher={name} is not installed (extras `slurm`, `ray`)")
    for var in ("PMT_SLURM_PARTITION", "PMT_SLURM_CPU_PARTITION", "PMT_SLURM_ACCOUNT", "PMT_SLURM_QOS"):
        monkeypatch.delenv(var, raising=False)
    cfg = _launcher(name)
    if name.startswith("slurm"):
        assert cfg["_target_"].endswith("submitit_launcher.SlurmLauncher")
        assert cfg["partition"] is None and cfg["account"] is None and cfg["qos"] is None
        assert cfg["tasks_per_node"] == 1 and cfg["max_num_timeout"] > 0
        if name in SLURM_RESOURCES:
            resources = {k: cfg[k] for k in SLURM_RESOURCES[name]}
            assert resources == SLURM_RESOURCES[name]
        monkeypatch.setenv("PMT_SLURM_PARTITION", "gpu-p")
        monkeypatch.setenv("PMT_SLURM_CPU_PARTITION", "cpu-p")
        monkeypatch.setenv("PMT_SLURM_ACCOUNT", "proj")
        cfg = _launcher(name)
        assert cfg["partition"] == ("cpu-p" if name == "slurm_cpu" else "gpu-p") and cfg["account"] == "proj"
    else:
        assert cfg["_target_"].endswith("ray_launcher.RayLauncher")
        # present as null: the plugin adds its 75 MB object store only where the key is missing,
        # and ray.init refuses any object_store_memory when it joins a running cluster
        assert "object_store_memory" in cfg["ray"]["init"] and cfg["ray"]["init"]["object_store_memory"] is None
        assert cfg["ray"]["remote"]["num_gpus"] == (0 if name == "ray_cpu" else 1)
        assert cfg["ray"]["remote"]["max_calls"] == 1


# ---------------------------------------------------------------------------- Slurm batch script


def _fake_slurm(tmp_path: Path) -> tuple[dict, Path]:
    bin_dir, copy = tmp_path / "bin", tmp_path / "sbatch_script.sh"
    bin_dir.mkdir()
    (bin_dir / "srun").write_text("#!/bin/sh\nexit 0\n")
    stand_in = f'#!/bin/sh\ncp "$1" {copy}\necho "sbatch: test stand-in, nothing submitted" >&2\nexit 1\n'
    (bin_dir / "sbatch").write_text(stand_in)
    for f in bin_dir.iterdir():
        f.chmod(0o755)
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PMT_SLURM_", "SLURM_"))}
    env.update(PATH=f"{bin_dir}{os.pathsep}{env['PATH']}", PMT_SLURM_PARTITION="gpu-p", PMT_SLURM_ACCOUNT="proj")
    return env, copy


def _sbatch_flags(script: str) -> dict[str, str]:
    return dict(re.findall(r"^#SBATCH --([a-z-]+)=(\S+)$", script, flags=re.MULTILINE))


@needs_submitit
def test_slurm_label_shards_become_one_job_array(tmp_path):
    """The documented command with hydra/launcher=slurm_gpu: one array task per shard, one GPU
    each, the partition and account from the environment, our setup lines before srun."""
    env, copy = _fake_slurm(tmp_path)
    sweep = tmp_path / "sweep"
    run = _run([*_script("make_pseudolabels"), "-m", "hydra/launcher=slurm_gpu", "labels.num_shards=4",
                "labels.shard=range(4)", f"hydra.sweep.dir={sweep}"], env)  # fmt: skip
    assert run.returncode != 0 and "test stand-in" in run.stderr, run.stderr[-2000:]
    script = copy.read_text()
    flags = _sbatch_flags(script)
    assert flags["array"] == "0-3%4"  # min(shards, array_parallelism) run at once
    assert flags["gpus-per-node"] == "1" and flags["cpus-per-task"] == "8" and flags["ntasks-per-node"] == "1"
    assert flags["partition"] == "gpu-p" and flags["account"] == "proj"
    assert flags["time"] == "240" and flags["mem"] == "64GB" and flags["job-name"] == "make_pseudolabels"
    body = script.split("# setup", 1)[1]
    assert body.index("export OMP_NUM_THREADS=$SLURM_CPUS_PER_TASK") < body.index("srun ")
    assert "submitit.core._submit" in body
    assert len(list((sweep / ".submitit").glob("*.pkl"))) == 4  # one pickled job per shard


# ---------------------------------------------------------------------------- submitit, local executor


@needs_submitit
def test_submitit_local_multirun_fills_one_label_store(world, tmp_path):
    """Label generation as a multirun through submitit (its local executor: the same pickled
    jobs a Slurm array runs): two processes, one shard each, one complete store."""
    data_root, store = world
    sweep = tmp_path / "sweep"
    run = _run([*_script("make_pseudolabels"), "-m", "hydra/launcher=submitit_local", *WORLD, "recon=tiny",
                "recon.epochs=1", "recon.splits=[train]", "labels.num_shards=2", "labels.shard=range(2)",
                f"data_root={data_root}", f"hydra.sweep.dir={sweep}"], timeout=600)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    (index,) = list((data_root / "labels").glob("*/single_trip-*/index.json"))
    labels = LabelStore.open(index.parent)
    assert set(labels.tokens) == {s.token for s in store.samples("train")}
    groups = [json.loads(p.read_text()) for p in (index.parent / "groups").glob("*.json")]
    assert sorted(t for g in groups for t in g["trips"]) == sorted(t.token for t in store.trips("train"))
    logs = sorted((sweep / ".submitit").glob("*/*_0_log.out"))
    assert len(logs) == 2  # two submitit jobs, one per shard
    outs = [p.read_text() for p in logs]
    assert all("Job completed successfully" in o for o in outs)
    assert any("label store" in o for o in outs)  # the job that completed the store scored it


# ---------------------------------------------------------------------------- torchrun


def test_torchrun_one_node_two_processes(world):
    """docs/scaleout.md's one-node command on the CPU (gloo): two ranks share the epoch."""
    data_root, store = world
    run = _run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                "scripts/train.py", "+exp=gt", *WORLD, f"data_root={data_root}", f"hydra.run.dir={data_root}/hydra",
                "device=cpu", "train.name=ddp", "train.batch_size=1", "train.epochs=1"])  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    report = json.loads((data_root / "runs" / "ddp" / "report.json").read_text())
    train_keyframes = len(store.samples("train"))
    assert report["world_size"] == 2 and report["steps"] == train_keyframes // 2  # 1 sample per rank and step
    assert report["evals"] and "| full |" in run.stdout
