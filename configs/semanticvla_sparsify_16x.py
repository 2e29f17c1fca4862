"""Table 6: sparsification ratio 16x (16 aggregation / 16 LV tokens per image at 224 px)."""
from configs import common


def get_config(variant: str = ""):
    config = common.ablation(common.semanticvla(), "semanticvla_sparsify_16x")
    config.model.sparsification_ratio = 16
    return common.select(config, variant)
