"""python -m svla_jax.port --src PATH --format FORMAT --out DIR [--verify] [--set sub.field=value ...]"""
from __future__ import annotations

import argparse
import json
import sys

from svla_jax.port import FORMATS, PortError, port


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m svla_jax.port", description=__doc__)
    parser.add_argument("--src", required=True, help="checkpoint file or directory")
    parser.add_argument("--format", required=True, choices=FORMATS)
    parser.add_argument("--out", required=True, help="output directory (DIR/params, DIR/port_config.json)")
    parser.add_argument("--verify", action="store_true", help="compare PyTorch and Flax outputs on random inputs")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="SUB.FIELD=VALUE",
                        help="sizes a checkpoint does not record, e.g. dino.num_heads=16, dino.image_size=224")
    parser.add_argument("--fill", choices=("dino", "siglip"), help="timm-vit: which tower the state dict is")
    parser.add_argument("--lora", choices=("merge", "keep"), default="merge", help="svla-torch: PEFT adapters")
    parser.add_argument("--base", help="svla-torch --lora merge: the OpenVLA checkpoint the adapters were trained on")
    args = parser.parse_args(argv)
    try:
        result = port(args.src, args.format, args.out, args.overrides, args.fill, args.lora, args.base)
    except (PortError, FileNotFoundError, FileExistsError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps({k: result.meta[k] for k in ("format", "fills", "num_params", "port_seconds", "dtypes",
                                                   "unfilled", "notes")}), file=sys.stderr)
    if args.verify:
        from svla_jax.port.verify import verify

        print(json.dumps(verify(result, args.src)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
