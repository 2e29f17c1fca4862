"""Table 5: Dense-Fuser off (features from block n-2), SA-Coupler on."""
from configs import common


def get_config(variant: str = ""):
    config = common.ablation(common.no_dense_fuser(common.semanticvla()), "semanticvla_no_dense_fuser")
    return common.select(config, variant)
