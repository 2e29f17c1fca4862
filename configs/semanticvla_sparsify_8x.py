"""Table 6: sparsification ratio 8x (32 aggregation / 32 LV tokens per image at 224 px)."""
from configs import common


def get_config(variant: str = ""):
    config = common.ablation(common.semanticvla(), "semanticvla_sparsify_8x")
    config.model.sparsification_ratio = 8
    return common.select(config, variant)
