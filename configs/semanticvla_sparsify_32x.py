"""Table 6: sparsification ratio 32x (8 aggregation / 8 LV tokens per image at 224 px)."""
from configs import common


def get_config(variant: str = ""):
    config = common.ablation(common.semanticvla(), "semanticvla_sparsify_32x")
    config.model.sparsification_ratio = 32
    return common.select(config, variant)
