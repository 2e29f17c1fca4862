"""Table 4: SA-Pruner (aggregation tokens + FiLM) on both towers."""
from configs import common


def get_config(variant: str = ""):
    config = common.ablation(common.semanticvla(), "semanticvla_pruner_sa_sa")
    m = config.model
    m.siglip_pruner = 'sa'
    m.dino_pruner = 'sa'
    return common.select(config, variant)
