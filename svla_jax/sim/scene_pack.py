"""Scene cache entries packed for transfer: the tasks of a suite share their large model arrays, stored once.

    python -m svla_jax.sim.scene_pack pack --suite spatial --out PACK_DIR [--tasks 0,3] [--part-mb 48]
    python -m svla_jax.sim.scene_pack unpack PACK_DIR [--cache-dir DIR]

A LIBERO scene's model.mjb is ~260 MB, ~97% of it textures, mesh and BVH arrays that every task of a suite
has byte for byte the same. A pack holds each task's model with those arrays zeroed (xz-compressed to about
a megabyte), its init_states.npy and meta.json, and every distinct large array once, xz-compressed, keyed
by its SHA-256; `unpack` writes ordinary cache entries (model.mjb) back, the arrays restored, and checks
each restored array's hash. So a suite travels to a machine without LIBERO (the GPU machine) in ~45 MB
instead of ~40 MB per task. The pack's files are cut into parts of at most --part-mb MB (`.partNN`), each
part a whole file of the transfer; unpack joins them.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import lzma
import pathlib
import shutil
import sys

import numpy as np

from svla_jax.atomic_file import atomic_path
from svla_jax.sim.scene import model_arrays

# MjModel arrays above this size are stored once per pack, by content
SHARED_ARRAY_BYTES = 1 << 20
MANIFEST = "pack.json"


def _large_fields(mj_model, min_bytes: int = SHARED_ARRAY_BYTES) -> dict[str, np.ndarray]:
    return {name: value for name, value in model_arrays(mj_model).items()
            if value.nbytes >= min_bytes and value.flags.writeable}


def _write_parts(data: bytes, path: pathlib.Path, part_bytes: int) -> list[str]:
    names = []
    for index, start in enumerate(range(0, max(len(data), 1), part_bytes)):
        name = f"{path.name}.part{index:02d}"
        with atomic_path(path.parent / name) as temp:
            temp.write_bytes(data[start:start + part_bytes])
        names.append(name)
    return names


def _read_parts(directory: pathlib.Path, names: list[str]) -> bytes:
    missing = [n for n in names if not (directory / n).is_file()]
    if missing:
        raise FileNotFoundError(f"scene pack {directory} lacks {missing}: copy every part of the pack")
    return b"".join((directory / n).read_bytes() for n in names)


def pack(suite: str, task_ids, out, cache_dir=None, part_mb: float = 48.0,
         min_shared_bytes: int = SHARED_ARRAY_BYTES) -> pathlib.Path:
    """Packs the cache entries of `task_ids` of `suite` (under cache_dir, default the scene cache) into `out`;
    returns the manifest's path."""
    import mujoco

    from svla_jax.sim.scene import default_cache_dir, load_scene_dir, task_dir

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    part_bytes = int(part_mb * 1e6)
    manifest = {"suite": suite, "arrays": {}, "tasks": {}}
    for task_id in task_ids:
        scene = load_scene_dir(task_dir(cache_dir or default_cache_dir(), suite, task_id))
        model = scene.mj_model
        fields = {}
        copy = _copy_model(model)
        for name, value in _large_fields(copy, min_shared_bytes).items():
            digest = hashlib.sha256(value.tobytes()).hexdigest()
            fields[name] = digest
            if digest not in manifest["arrays"]:
                raw = lzma.compress(np.ascontiguousarray(value).tobytes(), preset=9)
                manifest["arrays"][digest] = {"dtype": str(value.dtype), "shape": list(value.shape),
                                              "parts": _write_parts(raw, out / f"array_{digest[:16]}.xz", part_bytes)}
            value[...] = 0
        temp = out / f".{suite}_{task_id:02d}.mjb"
        mujoco.mj_saveModel(copy, str(temp))
        raw = lzma.compress(temp.read_bytes(), preset=9)
        temp.unlink()
        prefix = f"task{task_id:02d}"
        with atomic_path(out / f"{prefix}_init_states.npy") as path, open(path, "wb") as handle:
            np.save(handle, scene.init_states)
        with atomic_path(out / f"{prefix}_meta.json") as path:
            path.write_text(json.dumps(scene.meta, indent=1))
        manifest["tasks"][str(task_id)] = {"model_parts": _write_parts(raw, out / f"{prefix}_model.mjb.xz", part_bytes),
                                           "fields": fields}
    with atomic_path(out / MANIFEST) as path:  # last: marks the pack complete
        path.write_text(json.dumps(manifest, indent=1))
    return out / MANIFEST


def _copy_model(model):
    """A separate MjModel with the same content (mj_saveModel / load round trip, in memory)."""
    import mujoco

    size = mujoco.mj_sizeModel(model)
    buffer = np.zeros(size, np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return mujoco.MjModel.from_binary_path("model.mjb", {"model.mjb": buffer.tobytes()})


def unpack(pack_dir, cache_dir=None) -> list[pathlib.Path]:
    """Writes the pack's tasks as scene cache entries under cache_dir (default: the scene cache)."""
    import mujoco

    from svla_jax.sim.scene import default_cache_dir, task_dir

    pack_dir = pathlib.Path(pack_dir)
    if not (pack_dir / MANIFEST).is_file():
        raise FileNotFoundError(f"{pack_dir / MANIFEST} missing: not a complete scene pack "
                                "(`python -m svla_jax.sim.scene_pack pack` writes it last)")
    manifest = json.loads((pack_dir / MANIFEST).read_text())
    arrays: dict[str, np.ndarray] = {}
    written = []
    for task_id, task in manifest["tasks"].items():
        raw = lzma.decompress(_read_parts(pack_dir, task["model_parts"]))
        model = mujoco.MjModel.from_binary_path("model.mjb", {"model.mjb": raw})
        for name, digest in task["fields"].items():
            if digest not in arrays:
                info = manifest["arrays"][digest]
                value = np.frombuffer(lzma.decompress(_read_parts(pack_dir, info["parts"])), info["dtype"])
                value = value.reshape(info["shape"])
                if hashlib.sha256(value.tobytes()).hexdigest() != digest:
                    raise ValueError(f"scene pack {pack_dir}: array {digest[:16]} is corrupt (hash mismatch)")
                arrays[digest] = value
            getattr(model, name)[...] = arrays[digest]
        entry = task_dir(cache_dir or default_cache_dir(), manifest["suite"], int(task_id))
        entry.mkdir(parents=True, exist_ok=True)
        prefix = f"task{int(task_id):02d}"
        with atomic_path(entry / "model.mjb") as path:
            mujoco.mj_saveModel(model, str(path))
        shutil.copyfile(pack_dir / f"{prefix}_init_states.npy", entry / "init_states.npy")
        with atomic_path(entry / "meta.json") as path:  # last: marks the entry complete
            path.write_text((pack_dir / f"{prefix}_meta.json").read_text())
        written.append(entry)
    return written


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m svla_jax.sim.scene_pack", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("pack", help="pack cached scenes of a suite")
    p.add_argument("--suite", required=True)
    p.add_argument("--tasks", default="all", help="comma-separated task ids, or all")
    p.add_argument("--out", required=True)
    p.add_argument("--cache-dir", help="scene cache (default $SVLA_SIM_CACHE or ~/.cache/svla_jax/sim)")
    p.add_argument("--part-mb", type=float, default=48.0, help="largest file of the pack, in MB")
    u = sub.add_parser("unpack", help="write a pack's scenes into the scene cache")
    u.add_argument("pack_dir")
    u.add_argument("--cache-dir", help="scene cache (default $SVLA_SIM_CACHE or ~/.cache/svla_jax/sim)")
    args = parser.parse_args(argv)
    from svla_jax.sim.tasks import suite_key, suite_tasks

    try:
        if args.command == "pack":
            suite = suite_key(args.suite)
            ids = ([t.task_id for t in suite_tasks(suite, args.cache_dir)] if args.tasks == "all"
                   else [int(t) for t in args.tasks.split(",") if t.strip()])
            path = pack(suite, ids, args.out, args.cache_dir, args.part_mb)
            total = sum(f.stat().st_size for f in pathlib.Path(args.out).iterdir())
            print(f"packed {len(ids)} task(s) of {suite} into {path.parent} ({total / 1e6:.1f} MB)")
        else:
            entries = unpack(args.pack_dir, args.cache_dir)
            print(f"unpacked {len(entries)} scene(s): {', '.join(str(e) for e in entries)}")
    except (ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
