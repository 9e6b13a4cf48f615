#!/usr/bin/env python3
"""The Python side of `cargo bench --bench detector`: one YOLOX inference
through Python's onnxruntime on the input tensor the bench wrote (raw
float32, [1, 3, H, W]), with the bench's threads; prints the median and the
best of the timed runs in milliseconds as JSON. Needs `onnxruntime` (1.31,
the version the Rust side loads) and `numpy`."""
import json
import sys
import time

import numpy as np
import onnxruntime


def main():
    model, tensor_path, height, width, threads, runs = sys.argv[1:7]
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    session = onnxruntime.InferenceSession(model, options, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    tensor = np.fromfile(tensor_path, dtype=np.float32).reshape(1, 3, int(height), int(width))
    for _ in range(5):
        session.run(None, {name: tensor})
    times = []
    for _ in range(int(runs)):
        start = time.perf_counter()
        session.run(None, {name: tensor})
        times.append((time.perf_counter() - start) * 1000.0)
    times.sort()
    print(json.dumps({"version": onnxruntime.__version__, "median_ms": times[len(times) // 2], "best_ms": times[0]}))


if __name__ == "__main__":
    main()
