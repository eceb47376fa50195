"""Console entry points: `phrvla-precompute` and `phrvla-inspect`."""
