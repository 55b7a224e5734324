"""Collect a demonstration dataset, balanced over paths; physics decides the outcome.

    python train/collect.py --task plug --episodes 450 --out runs/data/plug --png plug.png
    python train/collect.py --task drawer --episodes 240 --out runs/data/drawer

Writes a dataset directory (shards + manifest, `vinejax.data.datasets`) and prints the
per-path statistics; on several devices each batch is split over all of them. Same as
`vinejax collect` (see `--help`).
"""

import sys

from vinejax.cli import main

if __name__ == "__main__":
    sys.exit(main(["collect", *sys.argv[1:]]))
