"""Upper bound of the pseudo-labels: post-processing of the synthetic world's TRUE BEV, scored by Chamfer AP.

    python scripts/eval_oracle_post.py                                  # default world, default post
    python scripts/eval_oracle_post.py world=tiny post=reference       # the reference's post-processing
    python scripts/eval_oracle_post.py post.lane_dilate_px=25 +oracle.every=3 +oracle.split=val
    python scripts/eval_oracle_post.py +oracle.out=results/oracle_default   # writes .json and .md there

Per keyframe of the world (no simulation needed), the true road classes at the true
pose go through mapping.labels.post.postprocess and are scored against the GT
(mapping.labels.oracle): per-class AP on the full range and on the observed area, and
the post-processing time per keyframe (OpenCV on `oracle.cv2_threads` threads, as
label generation runs one keyframe per worker). Without `post=...` the defaults
(conf/post/default.yaml) are used. Output: <out>.json and <out>.md, by default in
Hydra's run directory; the table is printed.
"""

from __future__ import annotations

import dataclasses
import os
import platform

import cv2
import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from mapping.configs import register_configs, to_dataclass
from mapping.data.synthetic import WorldConfig
from mapping.eval.io import write_results
from mapping.labels.oracle import OracleRunConfig, evaluate_oracle, markdown_report
from mapping.labels.post import PostConfig

register_configs()


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> float:
    OmegaConf.resolve(cfg)
    world = to_dataclass(cfg.world, WorldConfig)
    post = to_dataclass(cfg.post, PostConfig) if "post" in cfg else PostConfig()
    opts = to_dataclass(cfg.get("oracle", {}), OracleRunConfig)
    cv2.setNumThreads(opts.cv2_threads)
    hc = HydraConfig.get()
    post_name = hc.runtime.choices.get("post") or "default"
    out = opts.out or os.path.join(hc.runtime.output_dir, "oracle_post")

    evaluation = evaluate_oracle(world, post, split=opts.split, every=opts.every)
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, cv2 threads {cv2.getNumThreads()}"
    title = f"Oracle pseudo-labels (true BEV -> post={post_name}), world {world.name}, split {opts.split}"
    report = markdown_report(evaluation, title) + f"\nMachine: {machine}.\n"
    record = {
        **evaluation.to_dict(),
        "world": world.name,
        "post": post_name,
        "post_config": dataclasses.asdict(post),
        "options": dataclasses.asdict(opts),
        "machine": machine,
    }
    write_results(f"{out}.json", record, f"{out}.md", report)
    print(report, end="")
    print(f"wrote {out}.json and {out}.md")
    return evaluation.full.mean_ap


if __name__ == "__main__":
    main()
