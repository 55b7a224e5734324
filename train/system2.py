"""Train the System 2 planner model (proposals, world model, failure-aware value) on D_sys2.

    python train/system2.py --data runs/data/drawer --out runs/sys2/drawer --steps 2000
    python train/system2.py --data runs/data/drawer --out runs/sys2/drawer --resume
    python train/system2.py --data runs/data/plug --out runs/sys2/plug-tau07 --tau 0.7

Writes `checkpoint.safetensors` and `metrics.json` into --out (`vinejax.system2.training`).
Same as `vinejax train-system2` (see `--help`).
"""

import sys

from vinejax.cli import main

if __name__ == "__main__":
    sys.exit(main(["train-system2", *sys.argv[1:]]))
