"""Writes the golden store `tests/golden/store-vN.zarr` of the current format version N (run only on a bump).

    .venv/bin/python tests/golden/regenerate.py

It builds the test fixture dataset and tiny SigLIP exactly as `tests/conftest.py` does and runs
`phrvla-precompute` with the fixture store's arguments. Keep the older versions' stores (they test
that old stores still open). Commit the result together with the
`FORMAT_VERSION` bump in `phrvla/store.py` and the change to `docs/store-format.md`.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from conftest import make_fixture_dataset, make_fixture_store  # noqa: E402

from phrvla import tiny  # noqa: E402
from phrvla.store import FORMAT_VERSION  # noqa: E402

if __name__ == "__main__":
    out = HERE / f"store-v{FORMAT_VERSION}.zarr"
    shutil.rmtree(out, ignore_errors=True)
    with tempfile.TemporaryDirectory() as tmp:
        data = make_fixture_dataset(Path(tmp) / "fixture")
        make_fixture_store(out, data, tiny.build_siglip(Path(tmp) / "siglip"))
    print(f"wrote {out}")
