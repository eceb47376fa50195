"""`python -m phrvla.bench {precompute,layout,strided,train,scale} [options]`."""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m phrvla.bench")
    sub = p.add_subparsers(dest="which", required=True)
    from phrvla.bench import layout, precompute, scale, strided, train

    precompute.add_arguments(sub.add_parser("precompute", help="stage-one throughput vs. bare encoder and decoder"))
    layout.add_arguments(sub.add_parser("layout", help="chunk/shard/compression choices of the target store"))
    strided.add_arguments(sub.add_parser("strided", help="strided horizons: the supervised rows vs the whole window"))
    train.add_arguments(sub.add_parser("train", help="stage-two step and loader costs of the PHR targets"))
    scale.add_arguments(sub.add_parser("scale", help="stage-one frames/s on 1 and 2 Dask workers"))
    args = p.parse_args(argv)
    runs = {
        "precompute": precompute.run,
        "layout": layout.run,
        "strided": strided.run,
        "train": train.run,
        "scale": scale.run,
    }
    return runs[args.which](args)


if __name__ == "__main__":
    sys.exit(main())
