"""Stage-two costs, side by side in one run (interleaved rounds, medians of per-step times).

    aux_overhead            full step (data, forward, backward, optimizer) with the PHR head and store
                            targets / the same step with lambda = 0, no head, plain lerobot loader
    control_ratio           a second lambda = 0 run, built like the first / the first: what the comparison
                            reads between two identical runs (tiny policy only, by default; `--control`)
    online_overhead         the naive alternative (decode the supervised future frames through lerobot's
                            delta_timestamps and run the target encoder's architecture on them in the step) / plain
    loader_cost             samples/s of the plain lerobot DataLoader / samples/s of the one with targets
                            (the trainer's: recycled target buffers, each batch released once taken)
    target_read_efficiency  target bytes/s delivered by a targets-only DataLoader (same workers, recycled
                            buffers) / a sequential read of the store's files with a warm page cache into
                            memory in use (no fresh or copy-on-write pages on either side: the loaders'
                            workers live across rounds, as a trainer's live across its run)
    direct_vs_zarr          random H-row window reads in one process: phrvla.shards / zarr-python
    aux_flop_ratio          matrix-product FLOPs of one PHR step / one plain step (`torch.utils.flop_counter`,
                            forward and backward): the share of the work the head adds, whatever the machine

The ratios are medians of per-round ratios (`per_round` in the JSON line lists them), so they need not equal
the ratio of the median step times or rates printed beside them. `--no-online` leaves out the online variant
(`online_overhead` null), for long runs of the other figures.

The store has SigLIP-base-shaped latents (196 x 768, float16; `--target-shape tiny`: the demo's tiny
SigLIP, 16 x 64) filled with synthetic values (no encoder needed for timing); the policy is the tiny
debug SmolVLA (`--size tiny`, 96 px frames) or SmolVLA's real architecture around a SmolVLM2-500M-shaped
VLM (`--size real`, 256 px frames resized to 512), random weights in both cases (timing only).
"""

from __future__ import annotations

import argparse
import gc
import itertools
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from phrvla import tiny
from phrvla.bench.common import emit, machine, positive_int, timed
from phrvla.bench.precompute import SIZES
from phrvla.buffers import BUFFER, pooled_loader

CAM = "observation.images.wrist"
# the target encoder's architecture (random weights; the online variant runs it)
TARGET_ENCODERS = {"base": SIZES["base"], "tiny": tiny.DEMO_SIGLIP}


def _target_shape(arch: dict) -> tuple[int, int]:
    """(patches, dim) of a SigLIP architecture's latents."""
    return (arch["image_size"] // arch["patch_size"]) ** 2, arch["hidden_size"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--steps", type=int, default=10, help="timed steps per variant and round")
    p.add_argument(
        "--rounds",
        type=positive_int,
        help="interleaved rounds of the step variants (default: 40 for the tiny policy, whose per-round ratios "
        "spread over 0.7-1.4 on 2 cores, so that 9 rounds leave the median uncertain by +-0.1; 9 for the real one)",
    )
    p.add_argument(
        "--warmup",
        type=int,
        help="untimed steps of a variant before its timed ones in each round (default: 2 x workers + 1 for the tiny "
        "policy, whose steps would otherwise take the batches its loader prefetched while the others ran; 1 for the "
        "real one, whose workers make a batch in a small fraction of a step and are always ahead)",
    )
    p.add_argument(
        "--loader-rounds", type=positive_int, default=9, help="interleaved rounds of the loader-only figures"
    )
    p.add_argument(
        "--no-online",
        action="store_true",
        help="leave out the online-encoder variant (its step is the longest: more rounds of the other two fit)",
    )
    p.add_argument(
        "--control",
        action=argparse.BooleanOptionalAction,
        help="also time a second lambda = 0 run, built like the first, against it: `control_ratio`, the floor of the "
        "comparison itself (default: on for the tiny policy, whose ratios it bounds; off for the real one, whose "
        "third model would not fit in memory next to the others on machine A)",
    )
    p.add_argument(
        "--loader-batches", type=positive_int, default=48, help="timed batches per loader and round (after one untimed)"
    )
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--horizon", type=int, default=5)
    p.add_argument("--work", type=Path, help="scratch directory (default: a temporary one)")
    p.add_argument(
        "--size",
        choices=["tiny", "real"],
        default="tiny",
        help="policy size: the tiny debug SmolVLA, or SmolVLA's real architecture (SmolVLM2-500M, random weights)",
    )
    p.add_argument(
        "--threads",
        type=int,
        help="torch threads of the training process (default: cores - workers for the tiny policy, whose loader "
        "workers are always busy; torch's default for the real one, whose step is compute-bound)",
    )
    p.add_argument(
        "--head-width", type=int, help="the future head's width (default: the trainer's, a sixth of the expert's)"
    )
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cpu or cuda (bf16)")
    p.add_argument(
        "--target-shape",
        choices=sorted(TARGET_ENCODERS),
        help="latents in the store: SigLIP-base (196 x 768) or the demo's tiny SigLIP (16 x 64); default: the "
        "tiny ones for the tiny policy, SigLIP-base for the real one",
    )


def _store(path: Path, src, num_patches: int = 196, dim: int = 768) -> None:
    """A complete target store of synthetic SigLIP-base-shaped latents (timing only)."""
    from phrvla.store import StoreLayout, TargetStore

    attrs = {"dataset": src.identity(), "encoder": tiny.synthetic_encoder(num_patches, dim)}
    store = TargetStore.create(
        path, attrs=attrs, episodes=src.episodes, num_frames=src.total_frames, cameras=[CAM],
        num_patches=num_patches, dim=dim, layout=StoreLayout(),
    )  # fmt: skip
    rng = np.random.default_rng(0)
    for ep in src.episodes:
        s = rng.normal(size=(ep.length, num_patches, dim)).astype(np.float32)
        d = np.zeros_like(s)
        d[:-1] = s[1:] - s[:-1]
        rows = {"patch": s, "delta_patch": d, "mean": s.mean(1), "delta_mean": d.mean(1)}
        store.write_rows(CAM, ep.first, {k: v.astype(np.float16) for k, v in rows.items()})
    store.mark_complete(list(range(len(src.episodes))))


def _step_flops(run, it, step_fn, counter) -> int:
    """Matrix-product FLOPs (`torch.utils.flop_counter`: matmuls, convolutions, attention; no elementwise work) of
    one step's forward and backward."""
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counted:
        step_fn(run, next(it), next(counter))
    return counted.get_total_flops()


def _timed_steps(run, it, num_steps: int, step_fn, counter) -> list[float]:
    """Wall seconds of `num_steps` steps; `counter` numbers them (noise and time derive from the step)."""
    return [timed(lambda: step_fn(run, next(it), next(counter)))[0] for _ in range(num_steps)]  # CUDA synced


def run(args: argparse.Namespace) -> int:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from phrvla.dataset import LeRobotSource
    from phrvla.encoders import load_encoder
    from phrvla.policy.modeling_phrvla import TARGET, TARGET_MASK
    from phrvla.targets import TargetReader, TargetSpec, collate
    from phrvla.train import TrainConfig, prepare, train_step

    real = args.size == "real"
    # untimed steps of a variant per round: the batches its loader prefetched while the other variants ran
    # (free data; DataLoader's prefetch_factor is 2 per worker), and one more
    warm = args.warmup if args.warmup is not None else (1 if real else 2 * args.workers + 1)
    args.rounds = args.rounds or (9 if real else 40)
    args.control = not real if args.control is None else args.control
    total_steps = args.rounds * (args.steps + warm) + 4  # per variant; one epoch holds them all
    args.target_shape = args.target_shape or ("base" if real else "tiny")
    if args.threads is None and not real and args.device == "cpu":  # the tiny policy: leave the workers their cores
        args.threads = max(1, len(os.sched_getaffinity(0)) - args.workers)
    if args.threads:
        torch.set_num_threads(args.threads)  # what phrvla-train --threads does
    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        tmp = Path(tmp)
        px = 256 if real else 96  # camera frames; SmolVLA resizes them (512 px at real size)
        length = max(40, 2 * args.horizon)  # episodes longer than the horizon: most samples' steps are inside
        spec = tiny.SyntheticSpec(
            episode_lengths=[length] * -(-total_steps * args.batch_size // length),
            cameras={CAM: (px, px), "observation.images.front": (px, px)},
        )
        tiny.make_dataset(tmp / "data", repo_id="bench/train", spec=spec)
        src = LeRobotSource("bench/train", tmp / "data")
        arch = TARGET_ENCODERS[args.target_shape]
        _store(tmp / "store.zarr", src, *_target_shape(arch))
        vlm = tiny.build_smolvlm(tmp / "vlm", **(tiny.SMOLVLM2_500M if real else {}))
        overrides = () if real else tuple(tiny.SMOLVLA_DEBUG.items())  # real: SmolVLA's defaults
        if args.head_width:
            overrides += (("head_width", args.head_width),)

        def make(lam: float, name: str):
            cfg = TrainConfig(
                targets=tmp / "store.zarr", output_dir=tmp / name, vlm_path=str(vlm), lambda_align=lam,
                horizon=args.horizon, steps=total_steps, batch_size=args.batch_size, num_workers=args.workers,
                holdout_episodes=0, policy_overrides=overrides, progress=False, device=args.device,
            )  # fmt: skip
            return prepare(cfg)

        plain, phr = make(0.0, "plain"), make(0.02, "phr")
        head_width = phr.policy.config.head_width
        # lambda = 0 trains on lerobot's samples alone (no targets read), the same batches as PHR
        variants = {"plain": (plain, train_step), "phr": (phr, train_step)}
        if args.control:  # the same plain run again: what the comparison reads between two identical runs
            variants["control"] = (make(0.0, "control"), train_step)
        online = online_step = siglip = None
        if not args.no_online:
            siglip = load_encoder("siglip", str(tiny.build_siglip(tmp / "siglip", **arch)), args.device)
            offsets = [k / src.fps for k in range(args.horizon + 1)]
            online_ds = LeRobotDataset(
                "bench/train",
                root=tmp / "data",
                delta_timestamps={**plain.loader.dataset.delta_timestamps, CAM: offsets},
            )
            online = make(0.02, "online")
            online.loader = torch.utils.data.DataLoader(
                online_ds, batch_size=args.batch_size, num_workers=args.workers, shuffle=True, drop_last=True
            )
            preprocess = siglip.preprocessor()

            def online_step(run, batch, step):  # encode the H+1 future frames now, then train on their dynamics
                frames = batch[CAM]  # (B, H+1, 3, h, w) float in [0, 1]
                b = frames.shape[0]
                flat = (frames.flatten(0, 1) * 255).round().to(torch.uint8)
                s = siglip.encode(preprocess(flat)).reshape(b, args.horizon + 1, -1, siglip.info.dim)  # (B, H+1, P, D)
                batch[CAM] = frames[:, 0]
                batch[TARGET] = s[:, 1:] - s[:, :-1]
                batch[TARGET_MASK] = ~batch[f"{CAM}_is_pad"][:, 1:]
                return train_step(run, batch, step)

            variants["online"] = (online, online_step)
        iters = {name: iter(r.loader) for name, (r, _) in variants.items()}
        counters = {name: itertools.count(1) for name in variants}
        times = {name: [] for name in variants}
        names = list(variants)
        for k in range(args.rounds):
            first = k % len(names)
            for name in names[first:] + names[:first]:  # the order rotates: no variant always runs first
                r, fn = variants[name]
                _timed_steps(r, iters[name], warm, fn, counters[name])
                times[name].append(statistics.mean(_timed_steps(r, iters[name], args.steps, fn, counters[name])))
                del r, fn  # no run outlives the loop (they are freed below)
        # per round: the mean step (waits for data included); figures: medians over rounds, ratios taken per
        # round first (the rounds are interleaved, so a slow spell of the machine cancels out)
        step = {k: statistics.median(v) for k, v in times.items()}
        per_round = {k: [a / b for a, b in zip(times[k], times["plain"], strict=True)] for k in times if k != "plain"}
        # one more step of each, counted: the FLOPs a variant adds, against which its extra time can be read
        flops = {name: _step_flops(r, iters[name], fn, counters[name]) for name, (r, fn) in variants.items()}

        # loaders alone: lerobot samples vs samples + targets, and targets alone vs the disk; the models, their
        # optimizers and the step loaders' workers go first (at real size they fill much of the memory)
        loaders = {name: (r.loader.dataset, r.loader.collate_fn) for name, r in (("plain", plain), ("phr", phr))}
        del variants, iters, plain, phr, online, online_step
        siglip = preprocess = online_ds = None  # the online variant's encoder and samples
        gc.collect()
        reader = TargetReader(tmp / "store.zarr", TargetSpec(cameras=(CAM,), horizon=args.horizon))
        loaders["targets"] = (_TargetsOnly(reader, src.total_frames - args.horizon), collate)
        n_batches = args.loader_batches
        arr_dir = tmp / "store.zarr" / CAM / "delta_patch"  # the array the targets are read from
        files = [f for f in arr_dir.rglob("*") if f.is_file()]

        scratch = memoryview(bytearray(max(f.stat().st_size for f in files)))

        def sequential_bps() -> float:  # the store's files read start to end, page cache warm, into memory in use
            t = time.perf_counter()
            n = 0
            for f in files:
                with f.open("rb", buffering=0) as fh:
                    got = 0
                    while k := fh.readinto(scratch[got:]):
                        got += k
                n += got
            return n / (time.perf_counter() - t)

        def make_loader(dataset, collate_fn=None):
            # random samples with replacement: as many batches as asked for, whatever the dataset's size; workers
            # that live across rounds, as the trainer's live across a run (their buffers and decoders warm)
            sampler = torch.utils.data.RandomSampler(
                dataset, replacement=True, num_samples=(n_batches + 1) * args.batch_size
            )
            targets = getattr(dataset, "reader", None)  # PHR and targets alone: the trainer's recycled buffers
            loader, pool = pooled_loader(
                dataset, targets.batch_specs(args.batch_size) if targets is not None else None,
                batch_size=args.batch_size, num_workers=args.workers, sampler=sampler, collate_fn=collate_fn,
                persistent_workers=args.workers > 0,
            )  # fmt: skip
            return loader, (pool.release if pool is not None else lambda tag: None)  # released once taken

        def loader_rate(loader, release) -> float:
            it = iter(loader)
            release(next(it).get(BUFFER))
            t = time.perf_counter()
            for _ in range(n_batches):
                release(next(it).get(BUFFER))
            return n_batches * args.batch_size / (time.perf_counter() - t)

        # the loaders as the trainer builds them (its collate_fn; the targets alone read as PHRDataset reads a batch's),
        # interleaved rounds with the sequential read, ratios per round, medians
        built = {name: make_loader(*v) for name, v in loaders.items()}
        sequential_bps()  # the page cache warm
        rates = {"plain": [], "phr": [], "targets": [], "sequential": []}
        for _ in range(args.loader_rounds):
            for name, (loader, release) in built.items():
                rates[name].append(loader_rate(loader, release))
            rates["sequential"].append(sequential_bps())
        del built  # their workers stop
        gc.collect()
        bps = reader.bytes_per_sample()
        per_round["loader"] = [a / b for a, b in zip(rates["plain"], rates["phr"], strict=True)]
        per_round["read"] = [a * bps / b for a, b in zip(rates["targets"], rates["sequential"], strict=True)]
        ratio = {k: statistics.median(v) for k, v in per_round.items()}
        target_bps, seq_bps = statistics.median(rates["targets"]) * bps, statistics.median(rates["sequential"])
        # the read path itself, one process: zarr-python's Array slicing vs phrvla.shards.RowReader
        import zarr

        from phrvla.shards import RowReader

        starts = np.random.default_rng(0).integers(0, src.total_frames - args.horizon, 200)
        z, direct = zarr.open_array(arr_dir, mode="r"), RowReader(arr_dir)
        path_rate = {}
        for name, read in (
            ("zarr", lambda a: z[a : a + args.horizon]),
            ("direct", lambda a: direct.read(a, a + args.horizon)),
        ):
            read(0)
            t = time.perf_counter()
            for a in starts:
                read(int(a))
            path_rate[name] = len(starts) / (time.perf_counter() - t)

    result = {
        "bench": "train",
        "size": f"{'real-size (SmolVLM2-500M architecture)' if real else 'tiny'} policy, random "
        f"weights, {'SigLIP-base' if args.target_shape == 'base' else 'tiny-SigLIP'}-shaped targets "
        f"{_target_shape(TARGET_ENCODERS[args.target_shape])}",
        "machine": machine(),
        "batch_size": args.batch_size,
        "device": args.device,
        "horizon": args.horizon,
        "head_width": head_width,
        "workers": args.workers,
        "torch_threads": torch.get_num_threads(),
        "step_s": {k: round(v, 4) for k, v in step.items()},
        "step_GFLOP": {k: round(v / 1e9, 4) for k, v in flops.items()},  # matrix products, forward and backward
        "aux_flop_ratio": round(flops["phr"] / flops["plain"], 4),
        "aux_overhead": round(ratio["phr"], 3),
        "control_ratio": round(ratio["control"], 3) if "control" in ratio else None,
        "online_overhead": round(ratio["online"], 3) if "online" in ratio else None,
        "loader_cost": round(ratio["loader"], 3),
        "target_read_efficiency": round(ratio["read"], 3),
        "target_MBps": round(target_bps / 1e6, 1),
        "windows_per_s": {k: round(v, 1) for k, v in path_rate.items()},
        "direct_vs_zarr": round(path_rate["direct"] / path_rate["zarr"], 2),
        "sequential_MBps": round(seq_bps / 1e6, 1),
        "per_round": {  # the ratios the medians are taken over
            name: [round(x, 3) for x in per_round[k]]
            for name, k in (
                ("aux_overhead", "phr"),
                ("control_ratio", "control"),
                ("loader_cost", "loader"),
                ("target_read_efficiency", "read"),
            )
            if k in per_round
        },
    }
    online = f", online encoder {step['online']:.3f} s" if "online" in step else ""
    side_ratios = f"online_overhead {result['online_overhead']}  " if "online" in step else ""
    if "control" in step:
        side_ratios += f"control_ratio {result['control_ratio']}  "
    print(
        f"train step (mean of {args.steps} steps, median of {args.rounds} rounds): plain {step['plain']:.3f} s, "
        f"PHR {step['phr']:.3f} s{online}\n"
        f"  aux_overhead {result['aux_overhead']} (FLOPs {result['aux_flop_ratio']})  {side_ratios}"
        f"loader_cost {result['loader_cost']}  target_read_efficiency {result['target_read_efficiency']} "
        f"({result['target_MBps']} of {result['sequential_MBps']} MB/s)\n"
        f"  one-process window reads: zarr {path_rate['zarr']:.0f}/s, phrvla.shards {path_rate['direct']:.0f}/s "
        f"({result['direct_vs_zarr']}x)"
    )
    emit(result)
    return 0


class _TargetsOnly(torch.utils.data.Dataset):
    """The targets of frames 0 .. n-1 alone, a batch read at once as `PHRDataset` reads it."""

    def __init__(self, reader, n: int):
        self.reader, self.n = reader, n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int):
        return self.reader(i)

    def __getitems__(self, indices: list[int]):
        return self.reader.read_batch(indices)
