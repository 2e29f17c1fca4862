"""The data pipeline's configuration: a plain frozen dataclass, built from a dict or `config.data`.

Fields (defaults are SPEC's full-size LIBERO setting):

  data_dir           directory holding <name>/<version>/ TFDS datasets (e.g. .../modified_libero_rlds)
  datasets           dataset or mixture names, e.g. ("libero_4_task_suites",) or ("libero_goal_no_noops",);
                     'name:1.0.0' pins a version (else the newest). A comma-separated string is accepted.
  weights            None (every stored step equally likely) or one sampling weight per expanded dataset
  split              TFDS split to read ('train')
  image_size         side of the square images given to the model (224; tiny configs 56)
  chunk_size         K, actions per chunk (8 for LIBERO)
  prompt_len         P, fixed length of 'prompt_tokens' (LLM prompt, no BOS / EOS)
  text_len           M, fixed length of 'text_tokens' (SigLIP text tower input)
  batch_size         GLOBAL batch; each of the n processes produces batch_size / n samples
  augment            training augmentation on / off (off: plain resize; use off for evaluation data)
  augment_on         where the augmentation (and the resize) runs: "host" (the pipeline's threads, in OpenCV),
                     "device" (the pipeline only decodes; svla_jax.data.device_augment runs the same draws on
                     the accelerator, which train.main applies to each placed batch), or "auto" (the default:
                     device where JAX's default backend is a GPU or TPU, host on a CPU, where the matrices of
                     the device path cost more than OpenCV)
  seed               base of all randomness: batch of step s on process p is a function of (seed, s, p)
  llm_tokenizer_dir  local directory of the LLM tokenizer; None: embedded word-level tokenizer
  text_tokenizer_dir local directory of the SigLIP tokenizer; None: embedded word-level tokenizer
  llm_pad_id         pad id of prompt_tokens; None: the tokenizer's pad token (embedded: 0)
  text_pad_id        pad id of text_tokens; None: the tokenizer's pad token (embedded: 0)
  stats_cache_dir    where per-dataset statistics are cached; None: $SVLA_JAX_CACHE or ~/.cache/svla_jax
  num_workers        image-decode threads; 0: one per CPU core
  opencv_threads     cv2.setNumThreads when the pipeline starts its threads (default 1): the num_workers threads
                     already run one image each, and OpenCV's own pool inside every call would put up to
                     cores x cores threads on the cores; None leaves OpenCV's default (one per core)
  prefetch           batches being prepared ahead of the one returned

`DataConfig.from_mapping(config.data)` accepts an ml_collections ConfigDict or a dict; unknown keys are
an error naming them.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from svla_jax.data.errors import DataConfigError


@dataclasses.dataclass(frozen=True)
class DataConfig:
    data_dir: str
    datasets: tuple[str, ...] = ("libero_4_task_suites",)
    weights: tuple[float, ...] | None = None
    split: str = "train"
    image_size: int = 224
    chunk_size: int = 8
    prompt_len: int = 48
    text_len: int = 64
    batch_size: int = 128
    augment: bool = True
    augment_on: str = "auto"
    seed: int = 0
    llm_tokenizer_dir: str | None = None
    text_tokenizer_dir: str | None = None
    llm_pad_id: int | None = None
    text_pad_id: int | None = None
    stats_cache_dir: str | None = None
    num_workers: int = 0
    opencv_threads: int | None = 1
    prefetch: int = 2

    def __post_init__(self):
        datasets = self.datasets
        if isinstance(datasets, str):
            datasets = tuple(d.strip() for d in datasets.split(",") if d.strip())
        object.__setattr__(self, "datasets", tuple(datasets))
        if self.weights is not None:
            object.__setattr__(self, "weights", tuple(float(w) for w in self.weights))
        if not self.data_dir:
            raise DataConfigError("data.data_dir is empty; set it to the directory holding <name>/<version>/ datasets")
        for field, minimum in (("image_size", 1), ("chunk_size", 1), ("prompt_len", 1), ("text_len", 1),
                               ("batch_size", 1), ("seed", 0), ("num_workers", 0), ("prefetch", 1)):
            value = getattr(self, field)
            if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
                raise DataConfigError(f"data.{field} must be an integer >= {minimum}, got {value!r}")
        if self.opencv_threads is not None and (isinstance(self.opencv_threads, bool)
                                                or not isinstance(self.opencv_threads, int) or self.opencv_threads < 0):
            raise DataConfigError(f"data.opencv_threads must be None or an integer >= 0, got {self.opencv_threads!r}")
        if self.augment_on not in ("auto", "host", "device"):
            raise DataConfigError(f"data.augment_on must be 'auto', 'host' or 'device', got {self.augment_on!r}")
        if not isinstance(self.augment, bool):
            raise DataConfigError(f"data.augment must be True or False, got {self.augment!r}")

    @classmethod
    def from_mapping(cls, mapping: Mapping[str, Any] | Any) -> "DataConfig":
        """From a dict or an ml_collections ConfigDict (e.g. `config.data`)."""
        values = mapping.to_dict() if hasattr(mapping, "to_dict") else dict(mapping)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise DataConfigError(f"unknown data config field(s) {unknown}; the fields are {sorted(known)}")
        if "data_dir" not in values:
            raise DataConfigError("data config lacks 'data_dir' (the directory holding <name>/<version>/ datasets)")
        return cls(**values)
