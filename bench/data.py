"""Data pipeline throughput: samples/s of full batches (two 224 px views, augmentation, batch 32).

    python -m bench.data [--batches 40] [--batch-size 32] [--image-size 224] [--num-workers 0] [--no-augment]
                         [--augment-on auto|host|device]

Writes a synthetic LIBERO-like dataset (256 px JPEG frames of LIBERO's size, ~15 KB) with
svla_jax.data.write into a temporary directory, builds the DataPipeline on it, runs a few warm-up
batches, then times `--batches` batches from `pipeline.iterator()` (decode, crop, resize, colour jitter,
normalised action chunks, tokens) and prints one JSON object. With `--augment-on device` the threads only
decode and each batch is then put on the default device and augmented there (svla_jax.data.device_augment,
as train.main does), timed to the augmented images. samples_per_cpu_s (samples per second
of CPU time of all threads) does not depend on what else runs on the machine; cpu_utilisation is how
many cores the pipeline kept busy.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.data", description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--steps", type=int, nargs=2, default=(40, 60), metavar=("MIN", "MAX"))
    parser.add_argument("--stored-size", type=int, default=256, help="side of the stored frames")
    parser.add_argument("--batches", type=int, default=40)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--num-workers", type=int, default=0, help="0: one per CPU core")
    parser.add_argument("--no-augment", action="store_true")
    parser.add_argument("--augment-on", choices=("auto", "host", "device"), default="auto",
                        help="data.augment_on: OpenCV in the pipeline's threads, JAX on the default device, or "
                             "auto (device on a GPU / TPU, host on a CPU: train.main's default)")
    parser.add_argument("--opencv-threads", type=int, default=1,
                        help="data.opencv_threads: cv2.setNumThreads (OpenCV's own pool, beside the pipeline's "
                             "--num-workers threads; 0: OpenCV's default, one per core)")
    args = parser.parse_args(argv)

    from svla_jax.data.config import DataConfig  # noqa: PLC0415  (imports TensorFlow)
    from svla_jax.data.pipeline import DataPipeline  # noqa: PLC0415
    from svla_jax.data.synthetic import synthetic_episodes  # noqa: PLC0415
    from svla_jax.data.write import write_dataset  # noqa: PLC0415

    with tempfile.TemporaryDirectory(prefix="svla_bench_data_") as root:
        started = time.perf_counter()
        episodes = synthetic_episodes(0, args.episodes, tuple(args.steps), args.stored_size)
        write_dataset(episodes, root, "bench_synthetic_libero", episodes_per_shard=8)
        write_seconds = time.perf_counter() - started

        config = DataConfig(
            data_dir=root,
            datasets=("bench_synthetic_libero",),
            image_size=args.image_size,
            batch_size=args.batch_size,
            augment=not args.no_augment,
            augment_on=args.augment_on,
            num_workers=args.num_workers,
            opencv_threads=args.opencv_threads or None,
            stats_cache_dir=os.path.join(root, "stats_cache"),
        )
        started = time.perf_counter()
        pipeline = DataPipeline(config, process_index=0, process_count=1)
        load_seconds = time.perf_counter() - started
        table = pipeline.tables[0]
        jpeg_bytes = float(np.mean([len(b) for b in table.images]))

        iterator = pipeline.iterator(start_step=0)
        if pipeline.on_device:
            import jax  # noqa: PLC0415

            from svla_jax.data.device_augment import augment_batch  # noqa: PLC0415

            def produce():
                batch = augment_batch(jax.device_put(next(iterator)), args.image_size)
                return jax.block_until_ready(batch)
        else:
            produce = lambda: next(iterator)  # noqa: E731
        for _ in range(args.warmup):
            produce()
        started, cpu_started = time.perf_counter(), time.process_time()
        for _ in range(args.batches):
            batch = produce()
        seconds = time.perf_counter() - started
        cpu_seconds = time.process_time() - cpu_started
        pipeline.close()

    result = {
        "benchmark": "data_pipeline",
        "samples_per_s": round(args.batches * args.batch_size / seconds, 1),
        "batches_per_s": round(args.batches / seconds, 2),
        # CPU time of all threads: independent of other load on the machine.
        "samples_per_cpu_s": round(args.batches * args.batch_size / cpu_seconds, 1),
        "cpu_utilisation": round(cpu_seconds / seconds, 2),
        "batch_size": args.batch_size,
        "views": int(batch["images"].shape[1]),
        "image_size": args.image_size,
        "stored_image_size": args.stored_size,
        "mean_encoded_image_bytes": round(jpeg_bytes),
        "augment": not args.no_augment,
        "augment_on": "device" if pipeline.on_device else "host",
        "num_workers": pipeline.num_workers,
        "opencv_threads": __import__("cv2").getNumThreads(),
        "cpu_count": os.cpu_count(),
        "timed_batches": args.batches,
        "timed_seconds": round(seconds, 3),
        "dataset_episodes": table.num_episodes,
        "dataset_steps": table.num_steps,
        "write_seconds": round(write_seconds, 2),
        "load_seconds": round(load_seconds, 2),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
