"""Table 5: SA-Coupler off (7 per-DoF action tokens, one head), Dense-Fuser on."""
from configs import common


def get_config(variant: str = ""):
    config = common.ablation(common.no_sa_coupler(common.semanticvla()), "semanticvla_no_sa_coupler")
    return common.select(config, variant)
