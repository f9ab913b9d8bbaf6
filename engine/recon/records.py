"""Records engine.recon hands to its callers (light: no torch or warp import, for readers of stored stats)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class OptimiseStats:
    """What one reconstruction's optimise / optimise_many call did (JSON: its fields, losses by name)."""

    steps: int  # steps run by this call (0 when resumed at the end)
    seconds: float  # wall clock from the call's start to this reconstruction's last step
    it_per_s: float  # steps / seconds
    losses: dict[str, float]  # running losses at the end, by LOSS_NAMES
    concurrent: int = 1  # reconstructions optimised together in the call (their steps interleaved)
    step_graph: str = "off"  # "captured" (the fused step replayed as a CUDA graph), "off", or why capturing failed

    def to_json(self) -> dict:
        return {"steps": self.steps, "seconds": self.seconds, "it_per_s": self.it_per_s, "losses": dict(self.losses),
                "concurrent": self.concurrent, "step_graph": self.step_graph}

    @classmethod
    def from_json(cls, d: dict) -> "OptimiseStats":
        """From to_json's dict (records written before `concurrent` / `step_graph` existed read as 1 / "off")."""
        return cls(int(d["steps"]), float(d["seconds"]), float(d["it_per_s"]),
                   {str(k): float(v) for k, v in d["losses"].items()}, int(d.get("concurrent", 1)),
                   str(d.get("step_graph", "off")))
