"""Building blocks of every config: the full-size SemanticVLA (SPEC sections 1-2) and its tiny CPU form.

Each file in configs/ is one paper variant: `get_config(variant)` with variant '' (full size), 'small'
(trained from scratch on one GPU: every module at a few million parameters, 128 px images) or 'tiny'
(width <= 64, 2 layers, 56 px images, for CPU tests). `--config configs/x.py:small` selects it.
"""
from __future__ import annotations

import dataclasses

import ml_collections

from svla_jax.models.llama import llama2_7b
from svla_jax.models.siglip_text import siglip_so400m_text
from svla_jax.models.vit import dinov2_large_reg4, siglip_so400m

VARIANTS = ("", "small", "tiny")

# LoRA on every linear layer of the LLM and both ViTs' blocks (PEFT "all-linear" minus the LM head).
LORA_TARGETS = r"^(llm/layers_\d+|dino/blocks_\d+|siglip/blocks_\d+)/"


def _dict(dataclass_instance) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(dataclass_instance).items()}


def semanticvla() -> ml_collections.ConfigDict:
    """Full-size SemanticVLA on LIBERO: 32 aggregation / 32 LV / 5 VL tokens, 3 placeholders per step."""
    config = ml_collections.ConfigDict()
    config.name = "semanticvla"
    config.model = ml_collections.ConfigDict(dict(
        dino=_dict(dinov2_large_reg4()),
        siglip=_dict(siglip_so400m()),
        text=_dict(siglip_so400m_text()),
        llm=_dict(llama2_7b()),
        num_images=2,
        dino_pruner="sa",
        siglip_pruner="id",
        sparsification_ratio=8,
        num_vl_tokens=5,
        dense_fuser_pairs=[[2, 3], [11, 13], [20, 23]],
        dino_feature_block=-1,
        siglip_feature_block=-1,
        film=True,
        use_proprio=True,
        proprio_dim=8,
        action_dim=7,
        action_chunk=8,
        tokens_per_step=3,
        action_head="sa_coupler",
        head_blocks=2,
        attention="hybrid",
        bos_id=1,
        eos_id=2,
        similarity_noise_std=0.1,
        dtype="bfloat16",
        attention_impl="auto",  # cuDNN flash attention on a GPU (bf16), XLA's choice on CPU / fp32
        sequence_multiple=None,  # token sequences padded once to a multiple of this; None: 8 with cuDNN, else 1
        remat=False,
        remat_policy="nothing_saveable",  # jax.checkpoint_policies name, used when remat=True
        # backward: "explicit" (svla_jax/models/lora.py low_rank_update) or "autodiff" (same gradients);
        # separate_gemms: the adapters' GEMMs kept apart from the base layers' (explicit only; same values)
        lora=dict(rank=64, alpha=128.0, targets=LORA_TARGETS, backward="explicit", separate_gemms=False),
    ))
    # Sequence lengths of the text inputs (prompt for the LLM, instruction for the SigLIP text tower).
    config.prompt_len = 48
    config.text_len = 64
    # Training (SPEC section 2; train/loop.py and svla_jax/optim.py document every field).
    config.train = ml_collections.ConfigDict(dict(
        learning_rate=5e-4, warmup_steps=2000, decay_steps=80_000, final_learning_rate=1e-5,
        global_batch_size=128, weight_decay=0.0, grad_clip=0.0, seed=0,
        num_steps=80_000, accum_steps=1, log_every=10,
        frozen_dtype=None,  # None: model.dtype (bf16 base weights for the full-size model)
    ))
    config.init_from = None  # a directory made by `python -m svla_jax.port`
    # Data-specific DataConfig fields (svla_jax/data/config.py); sizes and seed derive from model / train.
    config.data = ml_collections.ConfigDict(dict(
        data_dir="", datasets="libero_4_task_suites", weights=None, augment=True, augment_on="auto",
        llm_tokenizer_dir=None, text_tokenizer_dir=None, llm_pad_id=None, text_pad_id=None,
        stats_cache_dir=None, num_workers=0, opencv_threads=1, prefetch=2,
    ))
    # Evaluation during training (train/evaluation.py): every_steps > 0 rolls the current parameters out in MJX
    config.eval = ml_collections.ConfigDict(dict(every_steps=0, suite="spatial", tasks="all", trials=10,
                                                 max_steps=None, image_size=256, solver="default", sim_cache=None))
    # svla_jax/sharding.py: mesh axes ('data', 'fsdp'); -1 takes the remaining devices.
    config.mesh = ml_collections.ConfigDict(dict(data=-1, fsdp=1, min_fsdp_size=2**18, rules=[]))
    config.checkpoint = ml_collections.ConfigDict(dict(
        every_steps=1000, keep_last=3, keep_every=10_000, asynchronous=True))
    return config


def no_dense_fuser(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Dense-Fuser off: features from OpenVLA's block n-2 of each tower (SPEC section 1)."""
    config.model.dense_fuser_pairs = []
    config.model.dino_feature_block = -2
    config.model.siglip_feature_block = -2
    return config


def no_sa_coupler(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """SA-Coupler off: 7 uncompressed per-DoF action tokens per step and a single head."""
    config.model.tokens_per_step = 7
    config.model.action_head = "single"
    return config


def ablation(config: ml_collections.ConfigDict, name: str) -> ml_collections.ConfigDict:
    """The paper's ablations train with LoRA rank 32 and batch 64 (appendix A.2)."""
    config.name = name
    config.model.lora.rank = 32
    config.model.lora.alpha = 64.0
    config.train.global_batch_size = 64
    return config


def tiny(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """The same variant at CPU size: 56 px images in 7 px patches (64 patches), 2 blocks, width <= 64."""
    m = config.model
    m.dino.update(image_size=56, patch_size=7, width=32, depth=2, num_heads=2, mlp_dim=64)
    m.siglip.update(image_size=56, patch_size=7, width=48, depth=2, num_heads=2, mlp_dim=96)
    if m.text is not None:
        m.text.update(vocab_size=1024, max_len=24, width=48, depth=2, num_heads=2, mlp_dim=96,
                      projection_dim=48)
    m.llm.update(vocab_size=1024, width=64, depth=2, num_heads=4, num_kv_heads=2, mlp_dim=128)
    if m.dense_fuser_pairs:
        m.dense_fuser_pairs = [[0, 0]]  # block 0 of 2: a fusion after the last block would feed nothing
    m.dtype = "float32"
    m.lora.update(rank=4, alpha=8.0)
    # long enough for OpenVLA's prompt template plus the longest LIBERO instruction (word-level tokenizer)
    config.prompt_len = 40
    config.text_len = 24
    config.train.global_batch_size = 8
    config.train.update(num_steps=200, warmup_steps=10, decay_steps=200, learning_rate=1e-3, log_every=1)
    config.mesh.min_fsdp_size = 1024  # so that the tiny model has FSDP-sharded leaves too
    config.checkpoint.update(every_steps=50, keep_every=None)
    return config


def small(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """The same variant at a size that trains from scratch on one GPU in minutes (no pretrained weights):
    128 px images in 16 px patches (64 per image), 4-block towers of width 128, a 4-layer LLM of width 256,
    every module of the variant kept, all weights trained (no LoRA; the SigLIP text tower stays frozen)."""
    m = config.model
    m.dino.update(image_size=128, patch_size=16, width=128, depth=4, num_heads=4, mlp_dim=512)
    m.siglip.update(image_size=128, patch_size=16, width=128, depth=4, num_heads=4, mlp_dim=512)
    if m.text is not None:
        m.text.update(vocab_size=1024, max_len=24, width=128, depth=2, num_heads=4, mlp_dim=512, projection_dim=128)
    m.llm.update(vocab_size=1024, width=256, depth=4, num_heads=4, num_kv_heads=4, mlp_dim=768)
    if m.dense_fuser_pairs:
        m.dense_fuser_pairs = [[0, 0], [2, 2]]
    m.dtype = "float32"
    m.lora.update(rank=0, alpha=0.0)
    config.prompt_len = 40  # OpenVLA's prompt template plus the longest LIBERO instruction (word-level tokenizer)
    config.text_len = 24
    config.train.update(learning_rate=3e-4, warmup_steps=500, decay_steps=20_000, final_learning_rate=1e-5,
                        global_batch_size=128, num_steps=20_000, weight_decay=1e-4, grad_clip=1.0, log_every=50)
    config.checkpoint.update(every_steps=1000, keep_last=2, keep_every=None)
    return config


def select(config: ml_collections.ConfigDict, variant: str) -> ml_collections.ConfigDict:
    if variant not in VARIANTS:
        raise ValueError(f"unknown config variant {variant!r}; valid variants: {list(VARIANTS)} "
                         f"('' is full size, e.g. configs/semanticvla.py:tiny)")
    return {"tiny": tiny, "small": small}.get(variant, lambda c: c)(config)
