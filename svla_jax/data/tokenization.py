"""Tokenisation of the LLM prompt and of the instruction for the SigLIP text tower.

Two tokenizers (`Tokenizers.llm`, `Tokenizers.text`), either

- loaded from local directories (`load_tokenizer`: transformers AutoTokenizer.from_pretrained(path,
  local_files_only=True); e.g. OpenVLA's Llama-2 tokenizer and SigLIP's), or
- the embedded default (`word_tokenizers`): word-level tokenizers whose vocabulary is the words of the
  prompt template and of the dataset's instructions (lower-cased, punctuation split off), with
  <s> = 1, </s> = 2, <pad> = a configurable id (default 0) and <unk> at the lowest free id; ids are
  contiguous (`<reserved_k>` fill any gap below a large pad id). The LLM one adds <s> like Llama, the
  text one appends </s> like SigLIP's tokenizer. Built deterministically from the sorted vocabulary.

Either pair is saved with a run (`save_tokenizers`: save_pretrained into <dir>/llm_tokenizer and
<dir>/text_tokenizer) and loaded back from there (`load_tokenizers`), so that a resumed run or an
evaluation uses exactly the ids the model was trained on.

The LLM prompt is OpenVLA's, `openvla_prompt(instruction)`:
    "In: What action should the robot take to {instruction.lower()}?\\nOut:"
tokenised WITHOUT special tokens (the model adds BOS / EOS around its sequence); the SigLIP text input
is the raw instruction tokenised with the tokenizer's own special tokens (SigLIP: trailing </s>).
Both are right-padded to a fixed length; a longer sequence is a TokenLengthError, never truncated.
"""
from __future__ import annotations

import dataclasses
import os
import pathlib
import re
from typing import Iterable, Sequence

import numpy as np

from svla_jax.data.errors import DataConfigError, TokenLengthError

PROMPT_TEMPLATE = "In: What action should the robot take to {instruction}?\nOut:"
LLM_TOKENIZER_DIR = "llm_tokenizer"
TEXT_TOKENIZER_DIR = "text_tokenizer"
BOS_ID = 1
EOS_ID = 2
_WORD_PATTERN = re.compile(r"\w+|[^\w\s]+")  # what tokenizers' Whitespace pre-tokenizer splits on


def openvla_prompt(instruction: str) -> str:
    """OpenVLA's prompt for one instruction."""
    return PROMPT_TEMPLATE.format(instruction=instruction.lower())


@dataclasses.dataclass(frozen=True)
class Tokenizers:
    """The LLM's tokenizer and the SigLIP text tower's (transformers tokenizers)."""

    llm: object
    text: object


def load_tokenizer(directory: str | os.PathLike):
    """A transformers tokenizer saved in a local directory (never the hub)."""
    from transformers import AutoTokenizer  # noqa: PLC0415  (heavy import, only when needed)

    path = pathlib.Path(directory).expanduser()
    if not path.is_dir():
        raise DataConfigError(
            f"tokenizer directory {path} does not exist; point data.llm_tokenizer_dir / data.text_tokenizer_dir "
            f"at a directory written by save_pretrained (tokenizer.json or tokenizer.model + tokenizer_config.json), "
            f"or leave them unset for the embedded word-level tokenizer"
        )
    try:
        return AutoTokenizer.from_pretrained(str(path), local_files_only=True)
    except (OSError, ValueError) as error:
        raise DataConfigError(f"could not load a tokenizer from {path}: {error}") from error


def word_vocabulary(texts: Iterable[str]) -> list[str]:
    """Sorted distinct lower-cased words / punctuation runs of the prompt template and `texts`."""
    words = set(_WORD_PATTERN.findall(PROMPT_TEMPLATE.format(instruction="").lower()))
    for text in texts:
        words.update(_WORD_PATTERN.findall(text.lower()))
    return sorted(words)


def build_word_tokenizer(words: Sequence[str], *, pad_id: int = 0, role: str = "llm"):
    """A PreTrainedTokenizerFast over `words`: <s> = 1, </s> = 2, <pad> = pad_id, <unk> = lowest free id.

    role 'llm' adds <s> in front (Llama's convention), 'text' appends </s> (SigLIP's).
    """
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors  # noqa: PLC0415
    from transformers import PreTrainedTokenizerFast  # noqa: PLC0415

    if pad_id in (BOS_ID, EOS_ID) or pad_id < 0:
        raise DataConfigError(f"pad id {pad_id} is taken: <s> is {BOS_ID} and </s> is {EOS_ID}; choose 0 or >= 3")
    if role not in ("llm", "text"):
        raise ValueError(f"role must be 'llm' or 'text', got {role!r}")
    reserved = {BOS_ID: "<s>", EOS_ID: "</s>", pad_id: "<pad>"}
    free_ids = (i for i in range(len(words) + 4 + pad_id) if i not in reserved)
    vocab = {token: i for i, token in reserved.items()}
    unk_id = next(free_ids)
    vocab["<unk>"] = unk_id
    for word in words:
        vocab[word] = next(free_ids)
    top = max(vocab.values())
    used = set(vocab.values())
    for filler, i in enumerate(i for i in range(top) if i not in used):
        vocab[f"<reserved_{filler}>"] = i
    tokenizer = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tokenizer.normalizer = normalizers.Lowercase()
    tokenizer.pre_tokenizer = pre_tokenizers.Whitespace()
    if role == "llm":
        tokenizer.post_processor = processors.TemplateProcessing(single="<s> $A", special_tokens=[("<s>", BOS_ID)])
    else:
        tokenizer.post_processor = processors.TemplateProcessing(single="$A </s>", special_tokens=[("</s>", EOS_ID)])
    return PreTrainedTokenizerFast(
        tokenizer_object=tokenizer, bos_token="<s>", eos_token="</s>", pad_token="<pad>", unk_token="<unk>"
    )


def word_tokenizers(instructions: Iterable[str], *, llm_pad_id: int = 0, text_pad_id: int = 0) -> Tokenizers:
    """The embedded default pair, built from the dataset's instructions."""
    words = word_vocabulary(instructions)
    return Tokenizers(
        llm=build_word_tokenizer(words, pad_id=llm_pad_id, role="llm"),
        text=build_word_tokenizer(words, pad_id=text_pad_id, role="text"),
    )


def save_tokenizers(tokenizers: Tokenizers, directory: str | os.PathLike) -> pathlib.Path:
    """save_pretrained both into <directory>/llm_tokenizer and <directory>/text_tokenizer."""
    root = pathlib.Path(directory)
    tokenizers.llm.save_pretrained(str(root / LLM_TOKENIZER_DIR))
    tokenizers.text.save_pretrained(str(root / TEXT_TOKENIZER_DIR))
    return root


def load_tokenizers(directory: str | os.PathLike) -> Tokenizers:
    """The pair saved by `save_tokenizers`."""
    root = pathlib.Path(directory)
    return Tokenizers(llm=load_tokenizer(root / LLM_TOKENIZER_DIR), text=load_tokenizer(root / TEXT_TOKENIZER_DIR))


def resolve_pad_id(tokenizer, pad_id: int | None, field: str) -> int:
    """`pad_id` if given, else the tokenizer's own; an error naming `field` if neither exists."""
    if pad_id is not None:
        return int(pad_id)
    if tokenizer.pad_token_id is None:
        raise DataConfigError(
            f"the tokenizer {type(tokenizer).__name__} ({getattr(tokenizer, 'name_or_path', '')}) has no pad token; "
            f"set data.{field} (OpenVLA's Llama tokenizer pads with 32000)"
        )
    return int(tokenizer.pad_token_id)


def tokenize_padded(
    tokenizer, texts: Sequence[str], length: int, pad_id: int, *, add_special_tokens: bool, field: str
) -> tuple[np.ndarray, np.ndarray]:
    """Token ids int32 [N, length] right-padded with pad_id, and mask bool [N, length] (True = token).

    Raises TokenLengthError naming the text and `field` (the config length to raise) when one is longer.
    """
    ids = np.full((len(texts), length), pad_id, np.int32)
    mask = np.zeros((len(texts), length), bool)
    for i, text in enumerate(texts):
        tokens = tokenizer(text, add_special_tokens=add_special_tokens)["input_ids"]
        if len(tokens) > length:
            raise TokenLengthError(
                f"{text!r} is {len(tokens)} tokens, longer than data.{field} = {length}; raise data.{field}"
            )
        ids[i, : len(tokens)] = tokens
        mask[i, : len(tokens)] = True
    return ids, mask


def tokenize_prompts(tokenizer, instructions: Sequence[str], length: int, pad_id: int) -> tuple[np.ndarray, np.ndarray]:
    """LLM ids of openvla_prompt(instruction), without BOS / EOS: int32 [N, length], bool [N, length]."""
    prompts = [openvla_prompt(instruction) for instruction in instructions]
    return tokenize_padded(tokenizer, prompts, length, pad_id, add_special_tokens=False, field="prompt_len")


def tokenize_instructions(tokenizer, instructions: Sequence[str], length: int, pad_id: int) -> tuple[np.ndarray, np.ndarray]:
    """SigLIP-tokenizer ids of the raw instructions (its own special tokens): int32 [N, length], bool [N, length]."""
    return tokenize_padded(tokenizer, list(instructions), length, pad_id, add_special_tokens=True, field="text_len")
