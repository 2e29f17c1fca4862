"""OpenVLA-OFT baseline: no pruning (256 fused patches per image from block n-2), no fusers or FiLM,
7 action tokens per step, one L1 MLP-ResNet head, fully bidirectional attention."""
from configs import common


def get_config(variant: str = ""):
    config = common.no_sa_coupler(common.no_dense_fuser(common.semanticvla()))
    config.name = "openvla_oft"
    m = config.model
    m.dino_pruner = "none"
    m.siglip_pruner = "none"
    m.film = False
    m.text = None
    m.attention = "bidirectional"
    return common.select(config, variant)
