"""SemanticVLA-Lite: 16 aggregation / 16 LV / 5 VL tokens (16x) and 1 action placeholder per step."""
from configs import common


def get_config(variant: str = ""):
    config = common.semanticvla()
    config.name = "semanticvla_lite"
    config.model.sparsification_ratio = 16
    config.model.tokens_per_step = 1
    return common.select(config, variant)
