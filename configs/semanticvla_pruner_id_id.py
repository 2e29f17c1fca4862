"""Table 4: ID-Pruner on both towers (SigLIP and DINOv2)."""
from configs import common


def get_config(variant: str = ""):
    config = common.ablation(common.semanticvla(), "semanticvla_pruner_id_id")
    m = config.model
    m.siglip_pruner = 'id'
    m.dino_pruner = 'id'
    return common.select(config, variant)
