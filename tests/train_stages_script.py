"""Several ``python -m epidiff.train TASK --params P`` runs inside ONE torchrun launch.

``python -m torch.distributed.run ... tests/train_stages_script.py TASK=PARAMS [TASK=PARAMS ...]``
opens the gloo process group once and runs the training command of each stage in turn in
every process (the command reuses an open group, as under any launcher that opened it), so a
test covers every stage under two processes with one interpreter start and one rendezvous.
"""

from __future__ import annotations

import sys

import torch

from epidiff.train.__main__ import main
from epidiff.train.distributed import cleanup_distributed, dist_info_from_env, init_distributed

if __name__ == "__main__":
    owned = init_distributed(dist_info_from_env(), torch.device("cpu"))
    try:
        for item in sys.argv[1:]:
            task, params = item.split("=", 1)
            rc = main([task, "--params", params, "--no-progress"])
            if rc:
                sys.exit(rc)
    finally:
        cleanup_distributed(owned)
