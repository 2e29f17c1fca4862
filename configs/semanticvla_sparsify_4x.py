"""Table 6: sparsification ratio 4x (64 aggregation / 64 LV tokens per image at 224 px)."""
from configs import common


def get_config(variant: str = ""):
    config = common.ablation(common.semanticvla(), "semanticvla_sparsify_4x")
    config.model.sparsification_ratio = 4
    return common.select(config, variant)
