"""Frames of a LeRobot dataset's image cameras: encoded images (PNG) in the dataset's data parquet files.

lerobot stores a camera of `dtype: image` as a struct column {bytes, path} of its data files (`embed_images`), and
a `LeRobotDataset` item carries PIL's decode of those bytes / 255 (the `datasets` Image feature, then ToTensor).
phrvla reads the same bytes, streamed from the memory-mapped file, and decodes them with PIL to uint8.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch

from phrvla.errors import PhrvlaError, first_line

BATCH_ROWS = 64  # rows of a camera's column decoded at a time: the pipeline's piece


class _Cursor:
    """A forward scan of one camera's column in one row group, a batch of rows at a time (memory: one batch)."""

    def __init__(self, file: pq.ParquetFile, camera: str, group: int):
        self.group, self.start, self.stop = group, 0, 0  # the current batch holds rows start..stop-1 of the group
        self._batches = file.iter_batches(batch_size=BATCH_ROWS, row_groups=[group], columns=[camera])
        self._bytes = None

    def row(self, r: int):
        """The image bytes (None: not embedded) of row `r` of the group, `r` >= `start`."""
        while r >= self.stop:
            batch = next(self._batches)
            self._bytes = batch.column(0).field("bytes")
            self.start, self.stop = self.stop, self.stop + batch.num_rows
        return self._bytes[r - self.start].as_py()


class DataFile:
    """One data parquet file of a dataset: where each global frame `index` is, and its image columns, read by a
    forward scan per camera (a worker's pieces of an episode come in order) from the memory-mapped file, so that a
    worker never holds more than a batch of a camera's images, however long the row group."""

    def __init__(self, path: Path):
        self.path = path
        try:
            self._file = pq.ParquetFile(path, memory_map=True)
            index = self._file.read(columns=["index"]).column(0).to_numpy()
        except Exception as e:  # cut short, not parquet, no `index` column: name the file
            raise PhrvlaError(f"cannot read the frames in {path} ({type(e).__name__}: {e}); restore the dataset") from e
        meta = self._file.metadata
        self._starts = np.cumsum([0] + [meta.row_group(g).num_rows for g in range(meta.num_row_groups)])  # [G + 1]
        self._order = np.argsort(index, kind="stable")
        self._sorted = index[self._order]
        self._cursors: dict[str, _Cursor] = {}  # camera -> its scan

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

    def _groups(self, pos: np.ndarray) -> np.ndarray:
        """The row group of each row position."""
        return np.searchsorted(self._starts, pos, side="right") - 1

    def images(self, camera: str, first: int, stop: int) -> list[bytes]:
        """The encoded images of `camera` for global frames `first..stop-1`."""
        pos = self.positions(first, stop)
        groups = self._groups(pos)
        out = []
        for i, (p, g) in enumerate(zip(pos.tolist(), groups.tolist(), strict=True)):
            r = p - int(self._starts[g])
            cursor = self._cursors.get(camera)
            if cursor is None or cursor.group != g or r < cursor.start:  # another group, or back: scan anew
                cursor = self._cursors[camera] = _Cursor(self._file, camera, g)
            try:
                blob = cursor.row(r)
            except Exception as e:  # pyarrow's errors: a damaged page, a column that is not {bytes, path}
                del self._cursors[camera]
                raise PhrvlaError(
                    f"cannot read camera '{camera}' in {self.path} ({type(e).__name__}: {first_line(e)}); restore or "
                    "re-convert the dataset"
                ) from e
            if blob is None:
                raise PhrvlaError(
                    f"frame {first + i} of camera '{camera}' in {self.path} has no image bytes (a path only); "
                    "re-convert the dataset with lerobot, which embeds its images"
                )
            out.append(blob)
        return out

    def digest(self, camera: str, first: int, stop: int) -> str:
        """sha256 of the sizes and value counts of `camera`'s column chunks in the row groups holding frames
        `first..stop-1`: like an MP4's sample tables, any re-encode or re-recording of those images changes them.
        Read from the file's footer alone. A rewrite of the file that regroups its rows changes it too, the
        images unchanged (a false alarm, as for a remuxed video), and so does a change to another episode of
        the same row group."""
        meta = self._file.metadata
        leaf = f"{camera}.bytes"
        pos = self.positions(first, stop)
        parts = []
        for g in np.unique(self._groups(pos)).tolist():
            rg = meta.row_group(g)
            chunks = [rg.column(j) for j in range(rg.num_columns) if rg.column(j).path_in_schema == leaf]
            if not chunks:
                raise PhrvlaError(f"{self.path} has no image column '{camera}'; restore or re-convert the dataset")
            chunk = chunks[0]
            parts.append([rg.num_rows, chunk.num_values, chunk.total_compressed_size, chunk.total_uncompressed_size])
        parts.append(pos.tolist()[:1])  # where the episode starts in the file
        return hashlib.sha256(json.dumps(parts).encode()).hexdigest()


class UnsupportedImages(PhrvlaError):
    """Images the encoders cannot take (16-bit or float): the whole camera is refused, not an episode."""


EIGHT_BIT = {"1", "L", "LA", "P", "PA", "RGB", "RGBA", "RGBX", "CMYK", "YCbCr"}  # PIL modes of 8-bit channels


def decode_images(blobs: list[bytes], where: str) -> torch.Tensor:
    """(T, 3, H, W) uint8 frames of encoded images as `datasets`' Image feature opens them for a `LeRobotDataset`
    item (PIL, turned by its EXIF orientation; the item is these / 255). 8-bit modes other than RGB (grayscale,
    RGBA, palette) are converted to RGB, as the encoders take three channels; 16-bit or float images (depth) are
    refused, their values would not survive the conversion."""
    from PIL import Image, ImageOps

    frames = []
    for blob in blobs:
        try:
            img = Image.open(io.BytesIO(blob))
            img.load()
        except Exception as e:
            raise PhrvlaError(f"an image of {where} cannot be decoded ({type(e).__name__}: {e}); restore it") from e
        if img.mode not in EIGHT_BIT:
            raise UnsupportedImages(
                f"the images of {where} are {img.mode} (16-bit or float, e.g. depth), and the encoders take 8-bit "
                "RGB; leave this camera out with --cameras"
            )
        if img.getexif().get(Image.ExifTags.Base.Orientation) is not None:  # as `datasets` decodes it
            img = ImageOps.exif_transpose(img)
        frames.append(torch.from_numpy(np.array(img if img.mode == "RGB" else img.convert("RGB"))))  # (H, W, 3)
    return torch.stack(frames).permute(0, 3, 1, 2).contiguous()  # (T, 3, H, W)
