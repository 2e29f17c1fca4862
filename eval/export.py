"""A training checkpoint reduced to what evaluation needs: `python -m eval.export --checkpoint RUN --out DIR`.

    python -m eval.export --checkpoint runs/small --out checkpoints/semanticvla_small_spatial --dtype bfloat16

Writes DIR/params (the full param tree; --dtype bfloat16 stores float32 leaves in bfloat16, half the bytes,
restored as float32 for a float32 model), DIR/assets (config.json, statistics, tokenizers) and DIR/export.json
(source step, dtype, sizes, the command and the git commit), without the optimizer state. `eval.main
--checkpoint DIR` evaluates it like the training step it came from.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import subprocess
import sys


def _commit() -> str | None:
    """HEAD of the checkout this module is in, '+dirty' when it has uncommitted changes; None outside git."""
    here = pathlib.Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10,
                              cwd=here).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=10, cwd=here).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (head + ("+dirty" if dirty else "")) or None


def export(checkpoint, out, dtype: str = "float32", command: str | None = None) -> pathlib.Path:
    import jax
    import jax.numpy as jnp
    import orbax.checkpoint as ocp

    from eval.policy_loading import PolicyLoadError, _restore_params, _step_dir

    source = pathlib.Path(checkpoint).expanduser().absolute()
    step_dir = _step_dir(source) if source.exists() else None
    if step_dir is None:
        raise PolicyLoadError(f"{source} holds no training checkpoint (<step>/params and <step>/assets, or "
                              "checkpoints/<step>/ under a workdir)")
    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"--dtype must be float32 or bfloat16, got {dtype!r}")
    params = _restore_params(step_dir / "params")
    if dtype == "bfloat16":
        params = jax.tree.map(lambda x: x.astype(jnp.bfloat16) if x.dtype == jnp.float32 else x, params)
    out = pathlib.Path(out).absolute()
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    ocp.Checkpointer(ocp.StandardCheckpointHandler()).save(out / "params", args=ocp.args.StandardSave(params))
    shutil.copytree(step_dir / "assets", out / "assets")
    leaves = jax.tree.leaves(params)
    record = {"source": str(step_dir), "step": int(step_dir.name) if step_dir.name.isdigit() else None,
              "dtype": dtype, "parameters": int(sum(x.size for x in leaves)),
              "bytes": int(sum(f.stat().st_size for f in out.rglob("*") if f.is_file())),
              "command": command, "commit": _commit()}
    (out / "export.json").write_text(json.dumps(record, indent=1))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eval.export", description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a training workdir (latest step) or <workdir>/checkpoints/<step>")
    parser.add_argument("--out", required=True)
    parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"),
                        help="storage dtype of float32 leaves (bfloat16 halves the size)")
    parser.add_argument("--command", help="the command that trained the checkpoint, recorded in export.json")
    args = parser.parse_args(argv)
    from eval.policy_loading import PolicyLoadError

    try:
        out = export(args.checkpoint, args.out, args.dtype, args.command)
    except (PolicyLoadError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"exported {json.loads((out / 'export.json').read_text())} to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
