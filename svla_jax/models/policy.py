"""The SemanticVLA policy (and, by configuration, OpenVLA-OFT and the paper's ablations).

Pipeline per sample (SPEC section 1):
  each of V images -> DINOv2 and SigLIP towers run in lockstep (Dense-Fuser between block pairs;
  SA-Pruner's aggregation tokens and FiLM inside its tower) -> per tower a pruner ('sa': aggregation
  tokens, 'id': ID-Pruner's LV tokens plus VL tokens, 'none': all patches) -> Sparse-Fuser
  (kept tokens of both towers side by side -> OpenVLA projector) and the VL tokens' own MLP ->
  LLM sequence [BOS][view 1: VL, fused][view 2 ...][proprio][prompt][action placeholders][EOS]
  -> hidden states of the placeholders -> action head -> normalised actions [B, K, 7].

Batch layout (numpy or jax arrays):
  images        uint8 or float [0,1]  [B, V, H, W, 3]   views in config order (image, wrist_image)
  proprio       float32               [B, proprio_dim]  normalised
  prompt_tokens int32                 [B, P]            LLM ids of the prompt, no BOS/EOS, right-padded
  prompt_mask   bool                  [B, P]
  text_tokens   int32                 [B, M]            SigLIP ids of the instruction (ID-Pruner only)
  text_mask     bool                  [B, M]
  actions       float32               [B, K, 7]         targets, for `loss`
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp

from svla_jax.models import masks
from svla_jax.models.action_heads import HEAD_KINDS, ActionHead, l1_loss
from svla_jax.models.attention import IMPLEMENTATIONS, resolve_implementation
from svla_jax.models.dense_fuser import DenseFusion
from svla_jax.models.id_pruner import IDPruner
from svla_jax.models.llama import FUSED_PROJECTIONS, Llama, LlamaConfig
from svla_jax.models.lora import NO_LORA, LoRAConfig
from svla_jax.models.projectors import FusedProjector, MLPProjector, sparse_fuse
from svla_jax.models.sa_pruner import SAPruner
from svla_jax.models.siglip_text import SiglipTextTower, TextConfig
from svla_jax.models.vit import ViTConfig, VisionTower

PRUNERS = ("sa", "id", "none")
TOWERS = ("dino", "siglip")
DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


@dataclasses.dataclass(frozen=True)
class SemanticVLAConfig:
    dino: ViTConfig
    siglip: ViTConfig
    llm: LlamaConfig
    text: TextConfig | None = None
    num_images: int = 2
    dino_pruner: str = "sa"
    siglip_pruner: str = "id"
    sparsification_ratio: int = 8  # kept tokens per tower = patches / ratio
    num_vl_tokens: int = 5
    dense_fuser_pairs: tuple[tuple[int, int], ...] = ((2, 3), (11, 13), (20, 23))
    dino_feature_block: int = -1  # -1: last block; -2: OpenVLA's second-to-last
    siglip_feature_block: int = -1
    film: bool = True
    use_proprio: bool = True
    proprio_dim: int = 8
    action_dim: int = 7
    action_chunk: int = 8
    tokens_per_step: int = 3
    action_head: str = "sa_coupler"
    head_blocks: int = 2
    attention: str = "hybrid"
    bos_id: int = 1
    eos_id: int = 2
    similarity_noise_std: float = 0.1
    dtype: str = "float32"
    attention_impl: str | None = None
    # Each tower's and the LLM's token sequence is padded once, at its end, to a multiple of this (padding
    # keys masked out, their outputs dropped): otherwise XLA pads odd lengths for cuDNN inside every
    # attention layer and token counts for its GEMMs at every projection (docs/BENCHMARKS.md, "Aligned
    # token counts"). None: 8 where attention resolves to cuDNN, else 1 (no padding).
    sequence_multiple: int | None = None
    remat: bool = False
    remat_policy: str = "nothing_saveable"
    lora: LoRAConfig = NO_LORA
    # the linear layers of the towers' blocks (the text tower's too), of the Dense-Fusers and of the
    # ID-Pruner's text projection add their biases after the GEMM, not in its epilogue
    # (vit.TransformerBlock): the inference layout's setting (deploy.inference_config)
    bias_after_gemm: bool = False

    def __post_init__(self):
        for tower in TOWERS:
            if self.pruner(tower) not in PRUNERS:
                raise ValueError(f"{tower}_pruner={self.pruner(tower)!r} is not one of {PRUNERS}")
        if (self.dino_pruner == "none") != (self.siglip_pruner == "none"):
            raise ValueError("pruning one tower and not the other leaves unequal token counts for the "
                             "Sparse-Fuser: set both pruners to 'none' or neither")
        if self.dino.num_patches != self.siglip.num_patches:
            raise ValueError(f"DINOv2 has {self.dino.num_patches} patches and SigLIP {self.siglip.num_patches}: "
                             "the fusers pair them one-to-one, so image and patch sizes must agree")
        if "id" in (self.dino_pruner, self.siglip_pruner) and self.text is None:
            raise ValueError("an ID-Pruner needs the SigLIP text tower: set model.text")
        if self.action_head not in HEAD_KINDS:
            raise ValueError(f"action_head={self.action_head!r} is not one of {HEAD_KINDS}")
        if self.attention not in masks.MODES:
            raise ValueError(f"attention={self.attention!r} is not one of {masks.MODES}")
        if self.attention_impl not in IMPLEMENTATIONS:
            raise ValueError(f"attention_impl={self.attention_impl!r} is not one of {IMPLEMENTATIONS} ('auto': "
                             "cuDNN flash attention on a GPU in bf16/fp16, XLA's choice otherwise)")
        if self.sequence_multiple is not None and (not isinstance(self.sequence_multiple, int)
                                                   or self.sequence_multiple < 1):
            raise ValueError(f"sequence_multiple={self.sequence_multiple!r} must be a positive int (1: no "
                             "padding) or None (8 with cuDNN attention, else 1)")
        if self.dtype not in DTYPES:
            raise ValueError(f"dtype={self.dtype!r} is not one of {tuple(DTYPES)}")
        if self.pruned and self.dino.num_patches % self.sparsification_ratio:
            raise ValueError(f"sparsification_ratio {self.sparsification_ratio} does not divide "
                             f"{self.dino.num_patches} patches")
        last = (self.feature_block("dino"), self.feature_block("siglip"))
        for pair in self.dense_fuser_pairs:
            if not (0 <= pair[0] <= last[0] and 0 <= pair[1] <= last[1]):
                raise ValueError(f"dense_fuser_pairs entry {pair} lies outside the blocks used "
                                 f"(DINOv2 0..{last[0]}, SigLIP 0..{last[1]})")
            for tower, block, stop in zip(TOWERS, pair, last):
                if block == stop and self.pruner(tower) == "sa":
                    raise ValueError(f"dense_fuser_pairs entry {pair} fuses after {tower}'s last used block, "
                                     f"whose patches nothing reads (its SA-Pruner keeps only aggregation tokens)")
        if self.llm.fused_projections and any(
                self.lora.applies_to(f"llm/layers_0/{block}/{name}") for block, name in FUSED_PROJECTIONS):
            raise ValueError("model.llm.fused_projections is an inference layout for merged weights; LoRA "
                             f"targets {self.lora.targets!r} would put adapters on the fused matrices: train "
                             "with fused_projections=False, then merge_lora and fuse_projections")
        if list(self.dense_fuser_pairs) != sorted(self.dense_fuser_pairs):
            raise ValueError(f"dense_fuser_pairs must be in increasing order, got {self.dense_fuser_pairs}")

    # ---- derived sizes -------------------------------------------------------------------------
    def pruner(self, tower: str) -> str:
        return getattr(self, f"{tower}_pruner")

    @property
    def token_multiple(self) -> int:
        """sequence_multiple resolved: what token sequences are padded to a multiple of."""
        if self.sequence_multiple is not None:
            return self.sequence_multiple
        return 8 if resolve_implementation(self.attention_impl, self.compute_dtype) == "cudnn" else 1

    def tower(self, tower: str) -> ViTConfig:
        return getattr(self, tower)

    def feature_block(self, tower: str) -> int:
        block = getattr(self, f"{tower}_feature_block")
        return block % self.tower(tower).depth

    @property
    def pruned(self) -> bool:
        return self.dino_pruner != "none"

    @property
    def num_kept_tokens(self) -> int:
        """Tokens per view that go through the Sparse-Fuser."""
        return self.dino.num_patches // self.sparsification_ratio if self.pruned else self.dino.num_patches

    @property
    def tokens_per_view(self) -> int:
        vl = sum(self.num_vl_tokens for t in TOWERS if self.pruner(t) == "id")
        return vl + self.num_kept_tokens

    @property
    def num_visual_tokens(self) -> int:
        return self.num_images * self.tokens_per_view

    @property
    def num_action_tokens(self) -> int:
        return self.action_chunk * self.tokens_per_step

    def action_start(self, prompt_len: int) -> int:
        """Index of the first action placeholder in the LLM sequence."""
        return 1 + self.num_visual_tokens + int(self.use_proprio) + prompt_len

    def seq_len(self, prompt_len: int) -> int:
        return self.action_start(prompt_len) + self.num_action_tokens + 1

    @property
    def compute_dtype(self):
        return DTYPES[self.dtype]

    def without_lora(self) -> "SemanticVLAConfig":
        """The config to apply params produced by `lora.merge_lora`."""
        return dataclasses.replace(self, lora=NO_LORA)

    def with_fused_projections(self) -> "SemanticVLAConfig":
        """The config to apply params whose `llm` went through `llama.fuse_projections`."""
        return dataclasses.replace(self, llm=dataclasses.replace(self.llm, fused_projections=True))

    @classmethod
    def from_dict(cls, model: Mapping[str, Any]) -> "SemanticVLAConfig":
        """Builds the config from `config.model` (an ml_collections ConfigDict or a dict)."""
        model = _to_dict(model)
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(model) - fields)
        if unknown:
            raise KeyError(f"unknown model config keys {unknown}; valid keys: {sorted(fields)}")
        kwargs = dict(model)
        kwargs["dino"] = _build(ViTConfig, model["dino"], "model.dino")
        kwargs["siglip"] = _build(ViTConfig, model["siglip"], "model.siglip")
        kwargs["llm"] = _build(LlamaConfig, model["llm"], "model.llm")
        kwargs["text"] = _build(TextConfig, model["text"], "model.text") if model.get("text") else None
        kwargs["lora"] = _build(LoRAConfig, model.get("lora") or {}, "model.lora")
        kwargs["dense_fuser_pairs"] = tuple(tuple(int(i) for i in p) for p in model.get("dense_fuser_pairs", ()))
        return cls(**kwargs)


def _to_dict(node):
    if hasattr(node, "to_dict"):
        node = node.to_dict()
    return dict(node)


def _build(cls, values, where):
    values = _to_dict(values)
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - fields)
    if unknown:
        raise KeyError(f"unknown keys {unknown} in {where}; valid keys: {sorted(fields)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    return cls(**values)


class SemanticVLA(nn.Module):
    config: SemanticVLAConfig

    def setup(self):
        c = self.config
        dtype, impl = c.compute_dtype, c.attention_impl
        self.dino = VisionTower(c.dino, c.lora, dtype, impl, c.bias_after_gemm)
        self.siglip = VisionTower(c.siglip, c.lora, dtype, impl, c.bias_after_gemm)
        self.llm = Llama(c.llm, c.lora, dtype, impl, c.remat, c.remat_policy)
        if c.text is not None and "id" in (c.dino_pruner, c.siglip_pruner):
            self.siglip_text = SiglipTextTower(c.text, dtype, impl, c.bias_after_gemm)
        for tower in TOWERS:
            width, depth = c.tower(tower).width, c.tower(tower).depth
            if c.pruner(tower) == "sa":
                setattr(self, f"{tower}_pruner", SAPruner(c.num_kept_tokens, width, depth, c.film, dtype))
            elif c.pruner(tower) == "id":
                setattr(self, f"{tower}_pruner",
                        IDPruner(c.num_kept_tokens, c.num_vl_tokens, c.similarity_noise_std, dtype,
                                 c.bias_after_gemm))
                setattr(self, f"{tower}_vl_projector", MLPProjector(c.llm.width, dtype))
        self.dense_fuser = [DenseFusion(dtype, c.bias_after_gemm) for _ in c.dense_fuser_pairs]
        self.projector = FusedProjector(c.llm.width, dtype)
        if c.use_proprio:
            self.proprio_projector = MLPProjector(c.llm.width, dtype)
        self.action_head = ActionHead(c.action_head, c.action_dim, c.llm.width, c.head_blocks, dtype)

    # ---- vision --------------------------------------------------------------------------------
    def _run_blocks(self, tower: str, tokens, start: int, stop: int, films, kv_length: int | None = None):
        """Blocks [start, stop) of a tower; films: each block's FiLM (gamma, beta) from encode_instruction
        (None: no FiLM); tokens from kv_length on are padding."""
        blocks = getattr(self, tower).blocks
        for i in range(start, stop):
            tokens = blocks[i](tokens, film=films[i] if films is not None else None, kv_length=kv_length)
        return tokens

    # ---- instruction ---------------------------------------------------------------------------
    def encode_instruction(self, batch: Mapping[str, jax.Array]) -> dict:
        """What the policy derives from the instruction alone, constant over an episode, per image
        (leading axis B * num_images): '<tower>_film', each SA-Pruner block's FiLM (gamma, beta), and
        'text' / 'text_mask', the ID-Pruners' SigLIP text features. `__call__(batch, instruction=...)`
        reuses it: at batch 1 the text tower and the FiLM layers are 27 + 24 weight reads per call.

            instruction = model.apply(variables, batch, method=SemanticVLA.encode_instruction)
        """
        c = self.config
        instruction = {}
        if "sa" in (c.dino_pruner, c.siglip_pruner) and c.film:
            prompt_mask = jnp.asarray(batch["prompt_mask"], bool)
            prompt_embeds = self.llm.embed(jnp.asarray(batch["prompt_tokens"], jnp.int32))
            weights = prompt_mask.astype(jnp.float32)[..., None]
            film_cond = (jnp.sum(prompt_embeds.astype(jnp.float32) * weights, axis=1)
                         / jnp.maximum(jnp.sum(weights, axis=1), 1.0))
            film_cond = jnp.repeat(film_cond, c.num_images, axis=0)
            for tower in TOWERS:
                if c.pruner(tower) == "sa":  # the blocks that run (all of them at init, to create every layer)
                    used = c.tower(tower).depth if self.is_initializing() else c.feature_block(tower) + 1
                    pruner = getattr(self, f"{tower}_pruner")
                    instruction[f"{tower}_film"] = tuple(pruner.film_params(i, film_cond) for i in range(used))
        if "id" in (c.dino_pruner, c.siglip_pruner):
            text_mask = jnp.asarray(batch["text_mask"], bool)
            text, _ = self.siglip_text(jnp.asarray(batch["text_tokens"], jnp.int32), text_mask)
            text = jax.lax.stop_gradient(text)  # the text tower is frozen: no backward pass through it
            instruction["text"] = jnp.repeat(text, c.num_images, axis=0)
            instruction["text_mask"] = jnp.repeat(text_mask, c.num_images, axis=0)
        return instruction

    def encode_images(self, images, instruction: Mapping[str, Any], train: bool):
        """images [B', H, W, 3] (views folded into the batch), instruction (encode_instruction) -> visual LLM
        tokens [B', tokens_per_view, D] and a dict of intermediate selections (for visualisation)."""
        c = self.config
        text, text_mask = instruction.get("text"), instruction.get("text_mask")
        tokens, prefix, real = {}, {}, {}
        for tower in TOWERS:
            tokens[tower] = getattr(self, tower).embed(images)
            prefix[tower] = c.tower(tower).num_prefix_tokens
            if c.pruner(tower) == "sa":
                tokens[tower] = getattr(self, f"{tower}_pruner").append(tokens[tower])
            real[tower] = tokens[tower].shape[1]  # the attention's kv_length: keys after it are padding
            tokens[tower] = pad_to_multiple(tokens[tower], c.token_multiple)
        num_patches = c.dino.num_patches
        patches = lambda tower: slice(prefix[tower], prefix[tower] + num_patches)

        done = {t: 0 for t in TOWERS}
        for fusion, pair in zip(self.dense_fuser, c.dense_fuser_pairs):
            for tower, block in zip(TOWERS, pair):
                tokens[tower] = self._run_blocks(tower, tokens[tower], done[tower], block + 1,
                                                 instruction.get(f"{tower}_film"), real[tower])
                done[tower] = block + 1
            dino_p, siglip_p = fusion(tokens["dino"][:, patches("dino")], tokens["siglip"][:, patches("siglip")])
            # written back by concatenation, not .at[:, span].set: under jax.pmap, jaxlib 0.11.2's Shardy
            # partitioner segfaults on the model with that dynamic-update-slice (tests/test_train_step.py)
            for tower, fused_patches in (("dino", dino_p), ("siglip", siglip_p)):
                span = patches(tower)
                tokens[tower] = jnp.concatenate([tokens[tower][:, :span.start], fused_patches,
                                                 tokens[tower][:, span.stop:]], axis=1)
        for tower in TOWERS:
            stop = c.feature_block(tower) + 1
            films = instruction.get(f"{tower}_film")
            tokens[tower] = self._run_blocks(tower, tokens[tower], done[tower], stop, films, real[tower])
            if self.is_initializing():  # create the unused blocks and head so the tree matches checkpoints
                rest = self._run_blocks(tower, tokens[tower], stop, c.tower(tower).depth, films, real[tower])
                if c.tower(tower).map_head:
                    getattr(self, tower).pool(getattr(self, tower).norm(rest[:, :prefix[tower] + num_patches]))
            tokens[tower] = tokens[tower][:, :real[tower]]

        kept, vl_tokens, aux = {}, [], {}
        for tower in TOWERS:
            kind = c.pruner(tower)
            if kind == "sa":
                kept[tower] = getattr(self, f"{tower}_pruner").extract(tokens[tower])
            elif kind == "id":
                selection = getattr(self, f"{tower}_pruner")(tokens[tower][:, patches(tower)], text, text_mask, train)
                kept[tower] = selection["lv_tokens"]
                vl_tokens.append(getattr(self, f"{tower}_vl_projector")(selection["vl_tokens"]))
                aux[f"{tower}_lv_indices"] = selection["lv_indices"]
                aux[f"{tower}_vl_indices"] = selection["vl_indices"]
            else:
                kept[tower] = tokens[tower][:, patches(tower)]
        fused = self.projector(sparse_fuse(kept["dino"], kept["siglip"]))
        return jnp.concatenate(vl_tokens + [fused], axis=1), aux

    # ---- full forward --------------------------------------------------------------------------
    def __call__(self, batch: Mapping[str, jax.Array], train: bool = False, return_aux: bool = False,
                 instruction: Mapping[str, Any] | None = None):
        """batch (see module docstring) -> normalised actions [B, K, action_dim] (and aux if asked).

        instruction: `encode_instruction(batch)` computed earlier for the same instruction (a control loop
        keeps it for the episode); None computes it here."""
        c = self.config
        images = jnp.asarray(batch["images"])
        if images.ndim != 5 or images.shape[1] != c.num_images:
            raise ValueError(f"batch['images'] has shape {images.shape}; expected [B, {c.num_images}, H, W, 3]")
        batch_size = images.shape[0]
        prompt_tokens = jnp.asarray(batch["prompt_tokens"], jnp.int32)
        prompt_mask = jnp.asarray(batch["prompt_mask"], bool)
        prompt_embeds = self.llm.embed(prompt_tokens)
        if instruction is None:
            instruction = self.encode_instruction(batch)
        wrong = {jnp.shape(leaf)[0] for leaf in jax.tree.leaves(instruction)} - {batch_size * c.num_images}
        if wrong:
            raise ValueError(f"the instruction's arrays have leading sizes {sorted(wrong)}, the batch "
                             f"{batch_size} x {c.num_images} images = {batch_size * c.num_images}: encode the "
                             "instruction from a batch of the same size")

        flat_images = images.reshape((batch_size * c.num_images,) + images.shape[2:])
        visual, aux = self.encode_images(flat_images, instruction, train)
        visual = visual.reshape(batch_size, c.num_visual_tokens, c.llm.width)

        special = lambda token: self.llm.embed(jnp.full((batch_size, 1), token, jnp.int32))
        parts = [special(c.bos_id), visual]
        if c.use_proprio:
            proprio = jnp.asarray(batch["proprio"], jnp.float32)
            if proprio.shape != (batch_size, c.proprio_dim):
                raise ValueError(f"batch['proprio'] has shape {proprio.shape}; expected ({batch_size}, {c.proprio_dim})")
            parts.append(self.proprio_projector(proprio)[:, None])
        parts += [prompt_embeds, jnp.zeros((batch_size, c.num_action_tokens, c.llm.width), c.compute_dtype),
                  special(c.eos_id)]
        sequence = jnp.concatenate([p.astype(c.compute_dtype) for p in parts], axis=1)

        prompt_len = prompt_tokens.shape[1]
        start = c.action_start(prompt_len)
        valid = jnp.concatenate([jnp.ones((batch_size, start - prompt_len), bool), prompt_mask,
                                 jnp.ones((batch_size, c.num_action_tokens + 1), bool)], axis=1)
        sequence = pad_to_multiple(sequence, c.token_multiple)  # padding: invalid, so attended by none
        valid = jnp.pad(valid, ((0, 0), (0, sequence.shape[1] - valid.shape[1])))
        mask = masks.attention_mask(valid, c.attention, block_start=start)
        hidden = self.llm(sequence, mask, masks.positions_from_valid(valid))

        action_hidden = hidden[:, start:start + c.num_action_tokens]
        step_tokens = action_hidden.reshape(batch_size, c.action_chunk, c.tokens_per_step * c.llm.width)
        actions = self.action_head(step_tokens)
        return (actions, aux) if return_aux else actions


def pad_to_multiple(tokens: jax.Array, multiple: int) -> jax.Array:
    """[B, T, D] -> [B, T', D]: zeros appended along T up to the next multiple of `multiple`."""
    extra = -tokens.shape[1] % multiple
    return jnp.pad(tokens, ((0, 0), (0, extra), (0, 0))) if extra else tokens


def loss_fn(model: SemanticVLA, params, batch, train: bool = True, rngs=None) -> jax.Array:
    """L1 loss of the policy on `batch['actions']`."""
    predicted = model.apply({"params": params}, batch, train=train, rngs=rngs)
    return l1_loss(predicted, jnp.asarray(batch["actions"]))


def example_batch(config: SemanticVLAConfig, batch_size: int = 1, prompt_len: int = 24, text_len: int | None = None,
                  key: jax.Array | None = None) -> dict[str, jax.Array]:
    """A random batch of the right shapes (for init, shape checks and benchmarks)."""
    key = jax.random.PRNGKey(0) if key is None else key
    keys = jax.random.split(key, 5)
    size = config.dino.image_size
    text_len = text_len or (config.text.max_len if config.text else 1)
    text_vocab = config.text.vocab_size if config.text else 2
    return dict(
        images=jax.random.randint(keys[0], (batch_size, config.num_images, size, size, 3), 0, 256).astype(jnp.uint8),
        proprio=jax.random.uniform(keys[1], (batch_size, config.proprio_dim), minval=-1, maxval=1),
        prompt_tokens=jax.random.randint(keys[2], (batch_size, prompt_len), 3, config.llm.vocab_size),
        prompt_mask=jnp.ones((batch_size, prompt_len), bool),
        text_tokens=jax.random.randint(keys[3], (batch_size, text_len), 0, text_vocab),
        text_mask=jnp.ones((batch_size, text_len), bool),
        actions=jax.random.uniform(keys[4], (batch_size, config.action_chunk, config.action_dim), minval=-1, maxval=1),
    )


def abstract_batch(config: SemanticVLAConfig, batch_size: int, prompt_len: int, text_len: int | None = None,
                   ) -> dict[str, jax.ShapeDtypeStruct]:
    """ShapeDtypeStructs of a batch: shapes without allocation (for lowering full-size models)."""
    return jax.eval_shape(lambda: example_batch(config, batch_size, prompt_len, text_len))


def init_params(model: SemanticVLA, key: jax.Array, batch: Mapping[str, Any] | None = None) -> dict:
    batch = example_batch(model.config, 1, 4) if batch is None else batch
    return model.init({"params": key, "noise": key}, batch, train=False)["params"]


def num_params(tree: Any) -> int:
    return int(sum(x.size for x in jax.tree.leaves(tree)))

