"""Frames of a LeRobot dataset's image cameras: encoded images (PNG) in the dataset's data parquet files.

lerobot stores a camera of `dtype: image` as a struct column {bytes, path} of its data files (`embed_images`), and
a `LeRobotDataset` item carries PIL's decode of those bytes / 255 (the `datasets` Image feature, then ToTensor).
phrvla reads the same bytes, a row group at a time, and decodes them with PIL to uint8.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch

from phrvla.errors import PhrvlaError


class DataFile:
    """One data parquet file of a dataset: where each global frame `index` is, and its image columns by row group."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self._file = pq.ParquetFile(path)
            index = self._file.read(columns=["index"]).column(0).to_numpy()
        except Exception as e:  # cut short, not parquet, no `index` column: name the file
            raise PhrvlaError(f"cannot read the frames in {path} ({type(e).__name__}: {e}); restore the dataset") from e
        meta = self._file.metadata
        self._starts = np.cumsum([0] + [meta.row_group(g).num_rows for g in range(meta.num_row_groups)])  # [G + 1]
        self._order = np.argsort(index, kind="stable")
        self._sorted = index[self._order]
        self._groups: dict[str, dict[int, object]] = {}  # camera -> {row group: its image bytes}, of its last read

    def positions(self, first: int, stop: int) -> np.ndarray:
        """Row positions in the file of global frames `first..stop-1`."""
        wanted = np.arange(first, stop)
        at = np.minimum(np.searchsorted(self._sorted, wanted), len(self._sorted) - 1)
        if not np.array_equal(self._sorted[at], wanted):
            raise PhrvlaError(
                f"{self.path} lacks frames {first}..{stop - 1} that the dataset's episode table places in it; "
                "restore or re-convert the dataset"
            )
        return self._order[at]

    def images(self, camera: str, first: int, stop: int) -> list[bytes]:
        """The encoded images of `camera` for global frames `first..stop-1`."""
        pos = self.positions(first, stop)
        groups = np.searchsorted(self._starts, pos, side="right") - 1
        last = self._groups.get(camera, {})
        # keep each camera's row groups of this read only: an episode's pieces come in order
        cache = {g: last[g] if g in last else self._group(camera, g) for g in set(groups.tolist())}
        self._groups[camera] = cache
        out = []
        for i, (p, g) in enumerate(zip(pos.tolist(), groups.tolist(), strict=True)):
            blob = cache[g][p - int(self._starts[g])].as_py()
            if blob is None:
                raise PhrvlaError(
                    f"frame {first + i} of camera '{camera}' in {self.path} has no image bytes (a path only); "
                    "re-convert the dataset with lerobot, which embeds its images"
                )
            out.append(blob)
        return out

    def _group(self, camera: str, group: int):
        """The image bytes of `camera` in one row group."""
        try:
            column = self._file.read_row_group(group, columns=[camera]).column(0).combine_chunks()
        except Exception as e:
            raise PhrvlaError(
                f"cannot read camera '{camera}' in {self.path} ({type(e).__name__}: {e}); restore the dataset"
            ) from e
        return column.field("bytes")

    def digest(self, camera: str, first: int, stop: int) -> str:
        """sha256 of the sizes and value counts of `camera`'s column chunks in the row groups holding frames
        `first..stop-1`: like an MP4's sample tables, any re-encode or re-recording of those images changes them,
        and a rewrite of the file's other columns does not."""
        meta = self._file.metadata
        leaf = f"{camera}.bytes"
        pos = self.positions(first, stop)
        parts = []
        for g in np.unique(np.searchsorted(self._starts, pos, side="right") - 1).tolist():
            rg = meta.row_group(g)
            chunks = [rg.column(j) for j in range(rg.num_columns) if rg.column(j).path_in_schema == leaf]
            if not chunks:
                raise PhrvlaError(f"{self.path} has no image column '{camera}'; restore or re-convert the dataset")
            chunk = chunks[0]
            parts.append([rg.num_rows, chunk.num_values, chunk.total_compressed_size, chunk.total_uncompressed_size])
        parts.append(pos.tolist()[:1])  # where the episode starts in the file
        return hashlib.sha256(json.dumps(parts).encode()).hexdigest()


def decode_images(blobs: list[bytes], where: str) -> torch.Tensor:
    """(T, 3, H, W) uint8 frames of encoded images as PIL opens them (`LeRobotDataset` items are these / 255).
    Modes other than RGB (grayscale, RGBA) are converted to RGB, as the encoders take three channels."""
    from PIL import Image

    frames = []
    for blob in blobs:
        try:
            img = Image.open(io.BytesIO(blob))
            img.load()
        except Exception as e:
            raise PhrvlaError(f"an image of {where} cannot be decoded ({type(e).__name__}: {e}); restore it") from e
        frames.append(torch.from_numpy(np.array(img if img.mode == "RGB" else img.convert("RGB"))))  # (H, W, 3)
    return torch.stack(frames).permute(0, 3, 1, 2).contiguous()  # (T, 3, H, W)
