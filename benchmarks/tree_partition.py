"""The topology-aware surrogate's partition of a grid: block sizes, and a figure.

Draws the grid's tree from the source down, each bus coloured by its block
(`ng.tree_partition(ng.feeder_tree(feeder), block_size)`), and prints the number of blocks,
their sizes and the parameters per hidden unit of width against the dense network's.

    python benchmarks/tree_partition.py [--feeder simbench:1-MV-rural--2-sw] [--block-size 32]
        [--out docs/img/partition.png]
"""

import argparse
import time

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from neogrid_jax import use_every_core  # noqa: E402

print(use_every_core())  # one CPU device per core, before JAX starts

import neogrid_jax as ng  # noqa: E402
from neogrid_jax._grids.catalogue import grid_by_name  # noqa: E402
from neogrid_jax._job.plots import plot_partition  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--feeder", default="simbench:1-MV-rural--2-sw")
    ap.add_argument("--block-size", type=int, default=32)
    ap.add_argument("--out", default="partition.png")
    args = ap.parse_args()
    feeder = grid_by_name(args.feeder).feeder
    parent = ng.feeder_tree(feeder)
    t0 = time.perf_counter()
    blocks = ng.tree_partition(parent, args.block_size)
    seconds = time.perf_counter() - t0
    sizes = np.array([b.size for b in blocks])
    n = feeder.n_bus
    print(
        f"{args.feeder}: {n} buses, {len(blocks)} blocks of at most {args.block_size} "
        f"(sizes {sizes.min()} to {sizes.max()}, median {np.median(sizes):g}), partitioned in "
        f"{seconds * 1e3:.1f} ms"
    )
    # per hidden unit: the dense network's unit has 2N inputs and N outputs; a block's unit
    # has 2 inputs and 1 output per bus of its block
    print(
        f"parameters per unit of width: dense {3 * n + 1:,}; per block, 3 x its buses + 1 "
        f"(mean {3 * sizes.mean() + 1:.0f})"
    )
    plot_partition(
        parent,
        blocks,
        args.out,
        title=f"{feeder.name}: blocks of the topology-aware surrogate "
        f"(block_size={args.block_size})",
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
