"""Benchmark scenes and the timing harness of the scripts/bench_* scripts (not part of the library)."""
