"""Streaming readers for PyTorch checkpoints: one tensor at a time, straight into its own buffer.

safetensors files are read by parsing their header (8-byte little-endian length + JSON) and
`readinto` a freshly allocated numpy array per tensor, so no file pages stay mapped into the
process (an mmap would count the whole touched shard in the resident set). Sharded checkpoints are
found through `model.safetensors.index.json`. Legacy `.bin`/`.pt` files go through
`torch.load(mmap=True, weights_only=True)` and are converted tensor by tensor.

bfloat16 is represented with `ml_dtypes.bfloat16` (what numpy-side JAX uses).
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
import struct
from typing import Iterator

import ml_dtypes
import numpy as np

SAFETENSORS_DTYPES = {
    "F64": np.float64, "F32": np.float32, "F16": np.float16, "BF16": ml_dtypes.bfloat16,
    "I64": np.int64, "I32": np.int32, "I16": np.int16, "I8": np.int8, "U8": np.uint8, "BOOL": np.bool_,
}
NUMPY_TO_SAFETENSORS = {np.dtype(v): k for k, v in SAFETENSORS_DTYPES.items()}


@dataclasses.dataclass(frozen=True)
class TensorInfo:
    """Where one tensor lives: file, byte range of its data, dtype, shape."""

    file: pathlib.Path
    start: int
    end: int
    dtype: np.dtype
    shape: tuple[int, ...]


def read_safetensors_header(path: pathlib.Path) -> dict[str, TensorInfo]:
    """path -> {key: TensorInfo} (no tensor data is read)."""
    with open(path, "rb") as f:
        (header_len,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(header_len))
    base = 8 + header_len
    infos = {}
    for key, entry in header.items():
        if key == "__metadata__":
            continue
        if entry["dtype"] not in SAFETENSORS_DTYPES:
            raise ValueError(f"{path}: tensor {key!r} has dtype {entry['dtype']}, which the porter does not read; "
                             f"supported: {sorted(SAFETENSORS_DTYPES)}")
        start, end = entry["data_offsets"]
        infos[key] = TensorInfo(path, base + start, base + end, np.dtype(SAFETENSORS_DTYPES[entry["dtype"]]),
                                tuple(entry["shape"]))
    return infos


class TensorSource:
    """A read-only mapping key -> numpy array over one or many checkpoint files, read lazily.

    `shapes` gives every key's shape without reading data; `read(key)` returns a new array.
    """

    def __init__(self, infos: dict[str, TensorInfo], torch_tensors: dict | None = None, origin: str = ""):
        self._infos = infos
        self._torch = torch_tensors or {}
        self.origin = origin

    @property
    def keys(self) -> list[str]:
        return sorted(set(self._infos) | set(self._torch))

    def shape(self, key: str) -> tuple[int, ...]:
        if key in self._infos:
            return self._infos[key].shape
        return tuple(self._torch[key].shape)

    def dtype(self, key: str) -> np.dtype:
        if key in self._infos:
            return self._infos[key].dtype
        return torch_to_numpy(self._torch[key][..., :0] if self._torch[key].ndim else self._torch[key]).dtype

    def order(self, key: str) -> tuple[str, int]:
        """A sort key that reads files front to back."""
        info = self._infos.get(key)
        return (str(info.file), info.start) if info else ("", 0)

    def read(self, key: str) -> np.ndarray:
        if key in self._torch:
            return torch_to_numpy(self._torch[key])
        if key not in self._infos:
            raise KeyError(f"tensor {key!r} is not in {self.origin}")
        info = self._infos[key]
        out = np.empty(info.shape, info.dtype)
        with open(info.file, "rb") as f:
            f.seek(info.start)
            view = memoryview(out.reshape(-1).view(np.uint8))
            if f.readinto(view) != info.end - info.start:
                raise IOError(f"{info.file}: tensor {key!r} is truncated (expected {info.end - info.start} bytes)")
        return out

    def __contains__(self, key: str) -> bool:
        return key in self._infos or key in self._torch


def torch_to_numpy(tensor) -> np.ndarray:
    """A torch CPU tensor (any float dtype incl. bfloat16) -> numpy array (a copy)."""
    import torch

    tensor = tensor.detach().cpu()
    if tensor.dtype == torch.bfloat16:
        return tensor.contiguous().view(torch.int16).numpy().view(ml_dtypes.bfloat16).copy()
    return tensor.contiguous().numpy().copy()


def numpy_to_torch(array: np.ndarray):
    import torch

    array = np.ascontiguousarray(array)
    if array.dtype == ml_dtypes.bfloat16:
        return torch.from_numpy(array.view(np.int16).copy()).view(torch.bfloat16)
    return torch.from_numpy(array.copy())


def open_source(path: str | pathlib.Path, prefer: str = "model") -> TensorSource:
    """A file (.safetensors, .bin, .pt, .pth) or a directory holding `<prefer>.safetensors`,
    `<prefer>.safetensors.index.json`, or `pytorch_model.bin` -> TensorSource."""
    path = pathlib.Path(path)
    if path.is_dir():
        for candidate in (f"{prefer}.safetensors.index.json", f"{prefer}.safetensors", "pytorch_model.bin.index.json",
                          "pytorch_model.bin"):
            if (path / candidate).exists():
                return open_source(path / candidate)
        raise FileNotFoundError(f"{path} holds no {prefer}.safetensors[.index.json] or pytorch_model.bin; "
                                f"files there: {sorted(p.name for p in path.iterdir())[:20]}")
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    if path.name.endswith(".index.json"):
        weight_map = json.loads(path.read_text())["weight_map"]
        files = sorted(set(weight_map.values()))
        if files and files[0].endswith(".safetensors"):
            infos = {}
            for name in files:
                shard = read_safetensors_header(path.parent / name)
                for key, info in shard.items():
                    if weight_map.get(key) != name:
                        raise ValueError(f"{path}: tensor {key!r} is in shard {name} but the index says "
                                         f"{weight_map.get(key)!r}; the index is stale")
                infos.update(shard)
            missing = sorted(set(weight_map) - set(infos))
            if missing:
                raise ValueError(f"{path} lists tensors no shard holds: {missing[:10]}")
            return TensorSource(infos, origin=str(path))
        tensors = {}
        for name in files:
            tensors.update(_torch_load(path.parent / name))
        return TensorSource({}, tensors, origin=str(path))
    if path.suffix == ".safetensors":
        return TensorSource(read_safetensors_header(path), origin=str(path))
    if path.suffix in (".bin", ".pt", ".pth"):
        return TensorSource({}, _torch_load(path), origin=str(path))
    raise ValueError(f"cannot read {path}: expected .safetensors, .safetensors.index.json, .bin, .pt or .pth")


def _torch_load(path: pathlib.Path) -> dict:
    import torch

    state = torch.load(path, map_location="cpu", mmap=True, weights_only=True)
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise ValueError(f"{path} holds a {type(state).__name__}, not a state dict")
    return {k: v for k, v in state.items() if hasattr(v, "shape")}


def iter_safetensors_write(path: pathlib.Path, tensors: Iterator[tuple[str, tuple[int, ...], np.dtype, callable]],
                           ) -> None:
    """Writes a safetensors file tensor by tensor: tensors yields (key, shape, dtype, make_array)."""
    entries = list(tensors)
    header, offset = {}, 0
    for key, shape, dtype, _ in entries:
        size = int(np.prod(shape)) * np.dtype(dtype).itemsize
        header[key] = {"dtype": NUMPY_TO_SAFETENSORS[np.dtype(dtype)], "shape": list(shape),
                       "data_offsets": [offset, offset + size]}
        offset += size
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(blob)))
        f.write(blob)
        for key, shape, dtype, make in entries:
            array = np.ascontiguousarray(make())
            if array.shape != tuple(shape) or array.dtype != np.dtype(dtype):
                raise ValueError(f"{key}: made {array.shape} {array.dtype}, declared {shape} {dtype}")
            f.write(memoryview(array.reshape(-1).view(np.uint8)))
            del array
