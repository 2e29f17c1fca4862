"""SemanticVLA (paper Tables 1-3): ID-Pruner on SigLIP, SA-Pruner on DINOv2, Dense- and Sparse-Fuser,
SA-Coupler with 3 placeholders per step, hybrid attention, 8x sparsification."""
from configs import common


def get_config(variant: str = ""):
    return common.select(common.semanticvla(), variant)
