"""Table 5: both Dense-Fuser and SA-Coupler off."""
from configs import common


def get_config(variant: str = ""):
    config = common.ablation(common.no_sa_coupler(common.no_dense_fuser(common.semanticvla())), "semanticvla_no_fuser_no_coupler")
    return common.select(config, variant)
