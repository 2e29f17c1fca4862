"""Table 4: SA-Pruner on SigLIP, ID-Pruner on DINOv2 (the swap)."""
from configs import common


def get_config(variant: str = ""):
    config = common.ablation(common.semanticvla(), "semanticvla_pruner_sa_id")
    m = config.model
    m.siglip_pruner = 'sa'
    m.dino_pruner = 'id'
    return common.select(config, variant)
