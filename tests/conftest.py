"""Test settings: one torch thread, as offbench runs every cell (see offbench.pipeline.cell_threads)."""

import torch

torch.set_num_threads(1)
