"""Benchmarks: `python -m phrvla.bench {precompute,layout,strided,train,scale}`; each prints ratios measured in
one run."""
