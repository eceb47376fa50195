"""Stage two's reader: the PHR targets of a frame, read from a target store next to LeRobot samples.

`TargetReader` turns a global frame index into (target (H, N, D), mask (H,)); `PHRDataset` wraps a
`LeRobotDataset` and adds them to every sample under `phr.target` / `phr.target_mask`. A sample
reads H rows per camera (H + 1 for strided differences), one contiguous window at stride 1, which is
the access the store's small chunks are laid out for, straight from the shard files (`phrvla.shards`). Targets
read as stored stay in the store's dtype (float16) until the trainer moves them to the device,
which halves what DataLoader workers pass to the main process; strided differences are float32.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from phrvla.buffers import BUFFER, batch_tensors, for_transport, worker_pool
from phrvla.errors import PhrvlaError, first_line
from phrvla.policy.configuration_phrvla import GRANULARITIES, TARGET_TYPES
from phrvla.policy.modeling_phrvla import TARGET, TARGET_MASK
from phrvla.shards import RowReader
from phrvla.store import TargetStore


@dataclass(frozen=True)
class TargetSpec:
    """Which targets to supervise; mirrors the target fields of `PHRVLAConfig`."""

    cameras: tuple[str, ...]  # store camera keys, concatenated along tokens when several
    granularity: str = "patch"  # "patch" or "mean"
    target_type: str = "dynamics"  # "dynamics" or "absolute"
    horizon: int = 5  # H
    stride: int = 1  # S

    def __post_init__(self):
        if self.granularity not in GRANULARITIES:
            raise PhrvlaError(f"--granularity must be one of {', '.join(GRANULARITIES)}, got '{self.granularity}'")
        if self.target_type not in TARGET_TYPES:
            raise PhrvlaError(f"--target must be one of {', '.join(TARGET_TYPES)}, got '{self.target_type}'")
        if self.horizon <= 0 or self.stride <= 0:
            raise PhrvlaError("--horizon and --stride must be positive")


class TargetReader:
    """Reads targets of single frames from a store; safe to pickle into DataLoader workers.

    Args:
        store_path: the target store.
        spec: what to read.
    """

    def __init__(self, store: str | Path | TargetStore, spec: TargetSpec):
        if not isinstance(store, TargetStore):
            store = TargetStore.open(store)  # validate now, in the parent, with clear errors
        self.store_path, self.spec = Path(store.path), spec
        missing = [c for c in spec.cameras if c not in store.cameras]
        if missing:
            raise PhrvlaError(
                f"camera '{missing[0]}' is not in target store {self.store_path}; it has: {', '.join(store.cameras)}"
            )
        self.num_tokens_per_camera = store.attrs["num_patches"] if spec.granularity == "patch" else 1
        self.dim = int(store.attrs["dim"])
        self.stored_itemsize = np.dtype(store.attrs["dtype"]).itemsize  # bytes per stored value (float16: 2)
        # as stored (float16) when read as stored; float32 when computed (differences of strided frames)
        computed = spec.target_type == "dynamics" and spec.stride > 1
        self.dtype = np.dtype(np.float32 if computed else store.attrs["dtype"])
        self.last_of_row = np.empty(store.num_frames, dtype=np.int64)  # (N,): last row of each row's episode
        for e in store.episodes():
            self.last_of_row[e.first : e.last + 1] = e.last
        flags = store.complete()  # one snapshot: a running precompute may complete more episodes meanwhile
        # episode index -> complete in the store when the reader was made
        self.complete = {e.index: bool(ok) for e, ok in zip(store.episodes(), flags, strict=True)}
        patch = spec.granularity == "patch"
        name = ("delta_patch" if patch else "delta_mean") if self._reads_deltas else ("patch" if patch else "mean")
        filled = store.filled_rows(flags)  # rows of complete episodes: a reader refuses them missing on disk
        self.arrays = {cam: RowReader(self.store_path / cam / name, filled) for cam in spec.cameras}  # maps lazily

    @property
    def _reads_deltas(self) -> bool:
        """Stride-1 dynamics are the stored deltas; everything else is computed from absolute latents."""
        return self.spec.target_type == "dynamics" and self.spec.stride == 1

    @property
    def shape(self) -> tuple[int, int, int]:
        """(H, N, D) of one sample's target."""
        return self.spec.horizon, self.num_tokens_per_camera * len(self.spec.cameras), self.dim

    def bytes_per_sample(self) -> int:
        """Bytes of target data one sample takes from the store (the chunks decoded for them may hold more rows):
        per camera, H rows (the stored deltas for stride-1 dynamics,
        absolute latents at t + S, ..., t + HS for absolute targets), or H + 1 absolute rows (t too) for strided
        dynamics, in the store's dtype."""
        h, n, d = self.shape
        rows = h + (self.spec.target_type == "dynamics" and not self._reads_deltas)
        return rows * n * d * self.stored_itemsize

    def __call__(self, index: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Targets of global frame `index`: ((H, N, D) `self.dtype`, (H,) bool mask of steps inside the episode)."""
        target = np.empty(self.shape, dtype=self.dtype)  # (H, N, D)
        mask = np.empty(self.spec.horizon, dtype=bool)  # (H,)
        self.read_into(index, target, mask)
        return torch.from_numpy(target), torch.from_numpy(mask)

    def batch_specs(self, batch_size: int) -> list[tuple[tuple[int, ...], torch.dtype]]:
        """(shape, dtype) of a batch's targets (B, H, N, D) and mask (B, H), as `read_batch` returns them."""
        h, n, d = self.shape
        dtype = torch.from_numpy(np.empty(0, self.dtype)).dtype
        return [((batch_size, h, n, d), dtype), ((batch_size, h), torch.bool)]

    def read_batch(self, indices: list[int]) -> dict[str, torch.Tensor]:
        """Targets of several frames, read straight into one batch tensor (in a DataLoader worker: a buffer of its
        loader's `BufferPool`, or new shared memory): {TARGET: (B, H, N, D), TARGET_MASK: (B, H) bool}, plus the
        pooled buffer's `BUFFER` tag."""
        specs = self.batch_specs(len(indices))
        pool = worker_pool()
        tag, (target, mask) = pool.take(specs) if pool is not None else (None, batch_tensors(specs))
        t, m = target.numpy(), mask.numpy()
        try:
            for k, index in enumerate(indices):
                self.read_into(index, t[k], m[k])
        except BaseException:
            if pool is not None:
                pool.give_back(tag)  # the batch is never sent: its buffer stays usable
            raise
        return {TARGET: target, TARGET_MASK: mask} | ({BUFFER: tag} if tag is not None else {})

    def read_into(self, index: int, target: np.ndarray, mask: np.ndarray) -> None:
        """Fills `target` (H, N, D) and `mask` (H,) with the targets of global frame `index`; 0 where invalid."""
        h, s = self.spec.horizon, self.spec.stride
        last = int(self.last_of_row[index])
        offsets = np.arange(1, h + 1) * s  # (H,): frame offsets of the supervised steps
        mask[:] = index + offsets <= last
        target[int(mask.sum()) :] = 0  # steps past the episode's end (the mask is a prefix)
        n = self.num_tokens_per_camera
        for i, cam in enumerate(self.spec.cameras):  # cameras side by side along the tokens
            self._camera(cam, index, offsets, mask, target[:, i * n : (i + 1) * n])

    def _camera(self, cam: str, t: int, offsets: np.ndarray, mask: np.ndarray, out: np.ndarray) -> None:
        """Fills `out` (H, n, D) with one camera's targets of frame t (valid steps only)."""
        n_valid = int(mask.sum())
        if n_valid == 0:
            return
        # a view shaped as the stored rows (basic slicing only, so writes land in `out`)
        valid = out[:n_valid] if self.spec.granularity == "patch" else out[:n_valid, 0]
        if self._reads_deltas:
            # y_k = s[t+k] - s[t+k-1] = delta[t+k-1]: rows t .. t+n_valid-1 of the stored deltas
            self.arrays[cam].read(t, t + n_valid, out=valid)
            return
        # s at t + k·S for the valid steps k (and at t for differences), those rows only
        steps = t + offsets[:n_valid]
        if self.spec.target_type == "absolute" and self.spec.stride == 1:  # rows t+1 .. t+n_valid, one window
            self.arrays[cam].read(t + 1, t + 1 + n_valid, out=valid)
            return
        if self.spec.target_type == "absolute":
            valid[...] = self.arrays[cam].read_rows(steps)
            return
        s = self.arrays[cam].read_rows(np.concatenate([[t], steps])).astype(self.dtype)  # (n_valid + 1, ...)
        valid[...] = s[1:] - s[:-1]


def control_pairing(rows: np.ndarray, seed: int) -> torch.Tensor:
    """The `--shuffle-targets` pairing: a uniformly random permutation of `rows` (the samples' global rows), fixed by
    `seed`; sample i gets the targets of row `pairing[i]`.

    Uniform on purpose: a sample's targets are then independent of the sample, its episode and its task, which is
    what the control must show the head cannot exploit. Its own episode's targets (about one sample in E) come at
    the same rate as any other episode's. Excluding them would not: with few training episodes, the targets of the
    other episodes lean against the sample's own (a brightening scene would get mostly dimming targets): a
    dependence the head could learn from the task text. (Two such pairings tried in session 16 gave held-out R²
    -0.004 and +0.011 on the test fixture, this one -0.027; pairing whole episodes with each other gave +0.045.)
    """
    perm = torch.randperm(len(rows), generator=torch.Generator().manual_seed(seed))
    return torch.as_tensor(np.asarray(rows, np.int64).ravel())[perm]


class PHRDataset(torch.utils.data.Dataset):
    """A `LeRobotDataset` whose samples also carry their PHR targets, joined by global frame index.

    Args:
        lerobot_dataset: samples (images, state, action chunk, task); its episodes must be complete
            in the store.
        reader: the target reader.
        shuffle_seed: when given, sample i gets the targets of a random sample (`control_pairing`): the
            `--shuffle-targets` control, which must not beat a trivial predictor.
    """

    def __init__(self, lerobot_dataset, reader: TargetReader, shuffle_seed: int | None = None):
        self.dataset, self.reader = lerobot_dataset, reader
        self.target_rows = None  # (len,) global row whose targets sample i gets, when shuffled
        if shuffle_seed is not None:
            hf = lerobot_dataset.hf_dataset.with_format("arrow")  # the column as it is (lerobot's transform: per row)
            self.target_rows = control_pairing(hf["index"].to_numpy(), shuffle_seed)
        episodes = lerobot_dataset.episodes or list(reader.complete)
        missing = [e for e in episodes if not reader.complete.get(e, False)]
        if missing:
            raise PhrvlaError(
                f"episodes {missing[:5]} are not complete in target store {reader.store_path}; "
                "finish phrvla-precompute first, or leave them out"
            )

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, i: int) -> dict:
        item = self._sample(i)
        target, mask = self.reader(self._row(i, item))
        item[TARGET], item[TARGET_MASK] = target, mask
        return item

    def __getitems__(self, indices: list[int]) -> _Samples:
        """A batch's samples; their targets are read straight into one batch tensor, which `collate` passes on
        instead of stacking the samples' views of it (one 12 MB copy and its page faults less per batch)."""
        items = [self._sample(i) for i in indices]
        rows = [self._row(i, item) for i, item in zip(indices, items, strict=True)]
        batched = self.reader.read_batch(rows)
        for b, item in enumerate(items):  # views: any collate_fn still works (it copies them, so no release is due)
            item[TARGET], item[TARGET_MASK] = batched[TARGET][b], batched[TARGET_MASK][b]
        return _Samples(items, batched)

    def _sample(self, i: int) -> dict:
        """Sample i of the lerobot dataset; one whose frames cannot be decoded (a video cut short after its header)
        is one line naming its episode and video files (was: torchcodec's error, in a worker's traceback)."""
        try:
            return self.dataset[i]
        except PhrvlaError:
            raise
        except Exception as e:
            ds = self.dataset  # the row's episode from its column alone: decoding the row (its images) fails again
            episode = ds.hf_dataset.select_columns(["episode_index"]).with_format("arrow")[int(i)]["episode_index"]
            episode = int(episode[0].as_py())
            files = [str(ds.root / ds.meta.get_video_file_path(episode, key)) for key in ds.meta.video_keys]
            raise PhrvlaError(
                f"sample {i} of episode {episode} cannot be read ({type(e).__name__}: {first_line(e)}); its video "
                f"files ({', '.join(files) or 'none: image frames'}) may be damaged or cut short: restore them from "
                "the dataset's source (checkpoints saved are kept: --resume then)"
            ) from e

    def _row(self, i: int, item: dict) -> int:
        """The global row whose targets sample i gets (its own, or another's with --shuffle-targets)."""
        return int(item["index"]) if self.target_rows is None else int(self.target_rows[i])


class _Samples(list):
    """A batch's lerobot samples plus its targets, already batched."""

    def __init__(self, items: list[dict], batched: dict[str, torch.Tensor]):
        super().__init__(items)
        self.batched = batched


def collate(batch) -> dict:
    """`default_collate`, plus the targets that `PHRDataset.__getitems__` (or `TargetReader.read_batch` alone)
    batched already (no second copy); pooled ones travel to the main process as their buffer's id."""
    from torch.utils.data import default_collate

    if isinstance(batch, dict):  # a batch of targets alone, as read_batch returns it
        return for_transport(batch)
    batched = getattr(batch, "batched", {})
    out = default_collate([{k: v for k, v in item.items() if k not in batched} for item in batch])
    return {**out, **for_transport(batched)}
