"""Console entry points: phrvla-precompute, -train, -inspect, -pipeline, -eval and -make-metaworld."""
