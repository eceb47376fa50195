"""Benchmarks: `python -m phrvla.bench {precompute,layout}`; each prints ratios measured in one run."""
