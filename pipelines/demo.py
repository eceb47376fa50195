"""`make demo`: stage one end to end on this machine, offline, in under a minute.

Records a small synthetic LeRobot v3.0 dataset (two cameras, moving square), builds a tiny
random-weight SigLIP locally (no hub needed; the store records that it is untrained), runs
`phrvla-precompute`, then `phrvla-inspect --check`. Pass `--encoder-path` to use a real checkpoint.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from phrvla import tiny

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=REPO / "outputs" / "demo", help="where the dataset and model go")
    p.add_argument("--out", type=Path, default=REPO / "stores" / "demo-siglip.zarr", help="target store")
    p.add_argument("--encoder-path", help="SigLIP checkpoint (default: a tiny random-weight one built here)")
    p.add_argument("--episodes", type=int, default=8)
    args = p.parse_args()

    t0 = time.perf_counter()
    dataset = args.work / "dataset"
    if not (dataset / "meta" / "info.json").exists():
        print(f"demo: recording a synthetic LeRobot dataset at {dataset}")
        lengths = [20 + 7 * (i % 4) for i in range(args.episodes)]
        spec = tiny.SyntheticSpec(
            episode_lengths=lengths,
            cameras={"observation.images.wrist": (96, 96), "observation.images.front": (96, 128)},
        )
        tiny.make_dataset(dataset, repo_id="phrvla/demo", spec=spec)
    encoder_path = args.encoder_path
    if encoder_path is None:
        encoder_path = args.work / "siglip-tiny"
        if not (encoder_path / "config.json").exists():
            print(f"demo: building a tiny SigLIP with RANDOM weights at {encoder_path} (no hub needed)")
            tiny.build_siglip(encoder_path, image_size=64, patch_size=16, hidden_size=64, num_layers=2)
    bin_dir = Path(sys.executable).parent
    cmd = [
        bin_dir / "phrvla-precompute", "--dataset", "phrvla/demo", "--root", dataset, "--encoder", "siglip",
        "--encoder-path", encoder_path, "--out", args.out,
    ]  # fmt: skip
    print("demo: $", " ".join(map(str, cmd)))
    subprocess.run(list(map(str, cmd)), check=True)
    check = [bin_dir / "phrvla-inspect", args.out, "--check"]
    print("demo: $", " ".join(map(str, check)))
    subprocess.run(list(map(str, check)), check=True)
    print(f"demo: done in {time.perf_counter() - t0:.0f} s; target store at {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
