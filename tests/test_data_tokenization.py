"""Prompt format, the embedded word-level tokenizers, save / load from a local directory, padding."""
import numpy as np
import pytest

from svla_jax.data.errors import DataConfigError, TokenLengthError
from svla_jax.data.tokenization import (
    BOS_ID,
    EOS_ID,
    build_word_tokenizer,
    load_tokenizer,
    load_tokenizers,
    openvla_prompt,
    resolve_pad_id,
    save_tokenizers,
    tokenize_instructions,
    tokenize_prompts,
    word_tokenizers,
    word_vocabulary,
)

INSTRUCTIONS = ["Put the bowl on the plate", "open the top drawer and put the bowl inside"]


def test_openvla_prompt():
    assert openvla_prompt("Put the Bowl on the plate") == (
        "In: What action should the robot take to put the bowl on the plate?\nOut:"
    )


def test_word_tokenizer_special_ids_and_roles():
    pair = word_tokenizers(INSTRUCTIONS, llm_pad_id=0, text_pad_id=0)
    for tokenizer in (pair.llm, pair.text):
        assert (tokenizer.bos_token_id, tokenizer.eos_token_id, tokenizer.pad_token_id) == (BOS_ID, EOS_ID, 0)
        assert sorted(tokenizer.get_vocab().values()) == list(range(len(tokenizer)))  # contiguous ids
    ids = pair.llm("put the bowl")["input_ids"]
    assert ids[0] == BOS_ID and EOS_ID not in ids  # Llama-like: BOS in front
    ids = pair.text("put the bowl")["input_ids"]
    assert ids[-1] == EOS_ID and BOS_ID not in ids  # SigLIP-like: EOS appended
    assert pair.llm("put the bowl", add_special_tokens=False)["input_ids"] == ids[:-1]
    unknown = pair.llm("put the zebra", add_special_tokens=False)["input_ids"]
    assert unknown[-1] == pair.llm.unk_token_id


@pytest.mark.parametrize("pad_id", [0, 3, 60])
def test_configurable_pad_id(pad_id):
    words = word_vocabulary(INSTRUCTIONS)
    tokenizer = build_word_tokenizer(words, pad_id=pad_id)
    assert tokenizer.pad_token_id == pad_id and tokenizer.convert_ids_to_tokens(pad_id) == "<pad>"
    assert len(tokenizer) == max(len(words) + 4, pad_id + 1)
    assert sorted(tokenizer.get_vocab().values()) == list(range(len(tokenizer)))
    ids, mask = tokenize_prompts(tokenizer, INSTRUCTIONS, 40, tokenizer.pad_token_id)
    assert np.all(ids[~mask] == pad_id) and pad_id not in ids[mask]
    with pytest.raises(DataConfigError, match="taken"):
        build_word_tokenizer(words, pad_id=EOS_ID)


def test_prompt_tokens_without_special_tokens_right_padded():
    pair = word_tokenizers(INSTRUCTIONS)
    ids, mask = tokenize_prompts(pair.llm, INSTRUCTIONS, 32, 0)
    assert ids.shape == (2, 32) and ids.dtype == np.int32 and mask.dtype == bool
    for row, instruction in enumerate(INSTRUCTIONS):
        n = int(mask[row].sum())
        assert np.all(mask[row, :n]) and not np.any(mask[row, n:])  # right-padded
        tokens = pair.llm.convert_ids_to_tokens(ids[row, :n].tolist())
        assert tokens[:4] == ["in", ":", "what", "action"] and tokens[-3:] == ["?", "out", ":"]
        assert " ".join(tokens[9:-3]) == instruction.lower()
        assert BOS_ID not in ids[row, :n] and EOS_ID not in ids[row, :n]
    text_ids, text_mask = tokenize_instructions(pair.text, INSTRUCTIONS, 16, 0)
    n = int(text_mask[0].sum())
    assert text_ids[0, n - 1] == EOS_ID and n == len(INSTRUCTIONS[0].split()) + 1


def test_too_long_is_an_error_naming_the_field():
    pair = word_tokenizers(INSTRUCTIONS)
    with pytest.raises(TokenLengthError, match=r"longer than data.prompt_len = 10; raise data.prompt_len"):
        tokenize_prompts(pair.llm, INSTRUCTIONS, 10, 0)
    with pytest.raises(TokenLengthError, match="data.text_len"):
        tokenize_instructions(pair.text, INSTRUCTIONS, 5, 0)


def test_save_and_load_from_a_local_directory(tmp_path):
    pair = word_tokenizers(INSTRUCTIONS, llm_pad_id=3, text_pad_id=0)
    save_tokenizers(pair, tmp_path)
    assert (tmp_path / "llm_tokenizer" / "tokenizer.json").is_file()
    loaded = load_tokenizers(tmp_path)
    for original, restored in ((pair.llm, loaded.llm), (pair.text, loaded.text)):
        assert restored.get_vocab() == original.get_vocab()
        assert restored.pad_token_id == original.pad_token_id
        for text in INSTRUCTIONS + ["unseen words here"]:
            assert restored(text)["input_ids"] == original(text)["input_ids"]
    with pytest.raises(DataConfigError, match="does not exist"):
        load_tokenizer(tmp_path / "missing")


def test_pad_id_resolution():
    tokenizer = word_tokenizers(INSTRUCTIONS).llm
    assert resolve_pad_id(tokenizer, None, "llm_pad_id") == 0
    assert resolve_pad_id(tokenizer, 7, "llm_pad_id") == 7

    class NoPad:
        pad_token_id = None

    with pytest.raises(DataConfigError, match="set data.llm_pad_id"):
        resolve_pad_id(NoPad(), None, "llm_pad_id")
