"""Training-step scaling over GPUs (issue 8): the full-size SemanticVLA step on 1, 2, 4, 8 devices.

    python -m bench.train_scaling --out DIR [--counts 1,2,4,8] [--fsdp 2] [--batch 16] [--steps 10] [--tiny]

For each device count N (up to the devices present) it runs `bench.train_step --which jax --devices N`
twice, in its own process each: with a `data` mesh (N x 1) and with a `data` x `fsdp` mesh
(N / F x F, F = --fsdp, where F divides N), the batch being --batch per device (global N * batch).
It writes DIR/<N>x<F>/jax.json, DIR/scaling.json and prints a Markdown table: samples/s, step time,
peak memory per device, MFU, and scaling efficiency = samples/s(N) / (N * samples/s(1, data mesh)).
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys


def efficiency_table(results: list[dict]) -> list[dict]:
    """Adds scaling_efficiency to each result (against the 1-device data-mesh run); rows sorted."""
    base = next((r for r in results if r.get("devices") == 1 and r.get("mesh", {}).get("fsdp") == 1
                 and "samples_per_s" in r), None)
    rows = []
    for r in sorted(results, key=lambda r: (r.get("devices", 0), r.get("mesh", {}).get("fsdp", 0))):
        row = dict(r)
        if base and "samples_per_s" in r:
            row["scaling_efficiency"] = round(r["samples_per_s"] / (r["devices"] * base["samples_per_s"]), 4)
        rows.append(row)
    return rows


def markdown(rows: list[dict]) -> str:
    lines = ["| devices | mesh (data x fsdp) | global batch | samples/s | step ms | peak GiB / device | MFU | efficiency |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "samples_per_s" not in r:
            lines.append(f"| {r.get('devices')} | {r.get('mesh')} | - | failed: {str(r.get('error'))[-120:]} |||||")
            continue
        mesh = f"{r['mesh']['data']} x {r['mesh']['fsdp']}"
        mfu = f"{100 * r['mfu']:.1f}%" if r.get("mfu") else "-"
        eff = f"{100 * r['scaling_efficiency']:.1f}%" if "scaling_efficiency" in r else "-"
        lines.append(f"| {r['devices']} | {mesh} | {r['batch']} | {r['samples_per_s']:.1f} | {r['step_ms']:.1f} | "
                     f"{r['peak_memory_gib']:.1f} | {mfu} | {eff} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True)
    p.add_argument("--counts", default="1,2,4,8")
    p.add_argument("--fsdp", type=int, default=2, help="fsdp axis size of the data x fsdp meshes")
    p.add_argument("--batch", type=int, default=16, help="per device")
    p.add_argument("--steps", type=int, default=10)
    p.add_argument("--tiny", action="store_true")
    p.add_argument("--timeout", type=int, default=600)
    p.add_argument("--available", type=int, help="devices present (default: ask JAX in a subprocess)")
    args = p.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    available = args.available or int(subprocess.run(
        [sys.executable, "-c", "import jax; print(len(jax.devices()))"], capture_output=True, text=True,
        check=True).stdout.split()[-1])
    counts = [n for n in (int(c) for c in args.counts.split(",")) if n <= available]
    results = []
    for n in counts:
        for fsdp in sorted({1, args.fsdp if n % args.fsdp == 0 and n > 1 else 1}):
            directory = out / f"{n}x{fsdp}"
            command = [sys.executable, "-m", "bench.train_step", "--which", "jax", "--out", str(directory),
                       "--batch", str(args.batch), "--steps", str(args.steps), "--devices", str(n), "--fsdp",
                       str(fsdp), "--timeout", str(args.timeout)] + (["--tiny"] if args.tiny else [])
            subprocess.run(command, env=dict(os.environ), capture_output=True, text=True)
            summary = directory / "summary.json"
            result = json.loads(summary.read_text()).get("jax", {}) if summary.exists() else {"error": "no summary"}
            result.setdefault("devices", n)
            result.setdefault("mesh", {"data": n // fsdp, "fsdp": fsdp})
            results.append(result)
            print(json.dumps({k: result.get(k) for k in ("devices", "mesh", "samples_per_s", "step_ms",
                                                         "peak_memory_gib", "mfu", "error")}), flush=True)
    rows = efficiency_table(results)
    (out / "scaling.json").write_text(json.dumps(rows, indent=1))
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
