"""GPU-side engine: warp kernels (engine.kernels), road surface reconstruction (engine.recon), sensor simulation (engine.sim)."""
