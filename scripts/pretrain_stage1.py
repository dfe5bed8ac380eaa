#!/usr/bin/env python
"""Cluster entry point of Stage-1 pre-training (same as `wajepa pretrain`).

Example (8 GPUs x 8 nodes, DeepSpeed ZeRO-2, as in the paper):
    python scripts/pretrain_stage1.py data.root=$OPENSCENE_DATA_ROOT data.split=trainval \
        init.encoder_checkpoint=/ckpt/vitl.pt trainer.devices=8 trainer.num_nodes=8 \
        trainer.strategy=deepspeed_stage_2
"""

import sys

from navsim_wajepa.train.pretrain import pretrain_cli

if __name__ == "__main__":
    sys.exit(pretrain_cli(sys.argv[1:]))
