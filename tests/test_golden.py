"""The committed golden store pins format version 1: a fresh store has the same layout, and it still opens."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import zarr

from phrvla.store import TargetStore

GOLDEN = Path(__file__).parent / "golden" / "store-v1.zarr"
# attributes that name this run rather than the format
VOLATILE = {"created", "phrvla_version"}
VOLATILE_DATASET = {"root", "fingerprint"}
VOLATILE_ENCODER = {"checkpoint", "resolved_path", "weights_sha256"}


def _metadata(store: Path) -> dict[str, dict]:
    docs = {}
    for f in sorted(store.rglob("zarr.json")):
        doc = json.loads(f.read_text())
        attrs = doc.get("attributes", {})
        for k in VOLATILE:
            attrs.pop(k, None)
        for k in VOLATILE_DATASET:
            attrs.get("dataset", {}).pop(k, None)
        for k in VOLATILE_ENCODER:
            attrs.get("encoder", {}).pop(k, None)
        docs[str(f.relative_to(store))] = doc
    return docs


def test_fresh_store_has_the_golden_layout(siglip_store):
    golden, fresh = _metadata(GOLDEN), _metadata(siglip_store)
    assert sorted(fresh) == sorted(golden)  # same groups and arrays
    for path in golden:
        assert fresh[path] == golden[path], path  # same shapes, dtypes, chunks, codecs, attributes


def test_golden_store_still_opens_and_reads(siglip_store):
    store = TargetStore.open(GOLDEN)
    assert store.attrs["format_version"] == 1 and store.complete().all()
    g = zarr.open_group(GOLDEN, mode="r")
    for cam in store.cameras:
        p = g[cam]["patch"][:].astype(np.float32)
        assert np.isfinite(p).all()
        np.testing.assert_allclose(g[cam]["mean"][:], p.mean(axis=1), atol=2e-3)
