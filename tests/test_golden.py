"""The committed golden stores pin the format: a fresh store has the current version's layout, and every
older version's store still opens and reads."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import zarr

from phrvla.store import FORMAT_VERSION, TargetStore
from phrvla.targets import TargetReader, TargetSpec

GOLDEN_DIR = Path(__file__).parent / "golden"
GOLDEN = GOLDEN_DIR / f"store-v{FORMAT_VERSION}.zarr"
VERSIONS = range(1, FORMAT_VERSION + 1)
# attributes that name this run rather than the format
VOLATILE = {"created", "phrvla_version"}
VOLATILE_DATASET = {"root", "fingerprint"}
VOLATILE_ENCODER = {"checkpoint", "resolved_path", "weights_sha256", "config_sha256"}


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


@pytest.mark.parametrize("version", VERSIONS)
def test_golden_stores_still_open_and_read(version):
    path = GOLDEN_DIR / f"store-v{version}.zarr"
    store = TargetStore.open(path)
    assert store.attrs["format_version"] == version and store.complete().all()
    g = zarr.open_group(path, mode="r")
    for cam in store.cameras:
        p = g[cam]["patch"][:].astype(np.float32)
        assert np.isfinite(p).all()
        np.testing.assert_allclose(g[cam]["mean"][:], p.mean(axis=1), atol=2e-3)
        reader = TargetReader(path, TargetSpec(cameras=(cam,), horizon=2))  # the trainer's read path
        target, mask = reader(0)
        assert mask.all()
        np.testing.assert_array_equal(target.numpy(), g[cam]["delta_patch"][0:2])


def test_version_1_stores_report_their_zstd_layout():
    assert TargetStore.open(GOLDEN_DIR / "store-v1.zarr").layout.cname == "zstd"
    assert TargetStore.open(GOLDEN).layout.cname == "lz4"
