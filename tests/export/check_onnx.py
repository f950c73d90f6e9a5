"""Checks a `skein export` graph outside skein: onnx.checker accepts it, and onnxruntime
computes, for every case in DATA (raw little-endian f32 files the Rust test wrote), the
loc and scale skein's own forward gave, and action = tanh(loc), message = action[2:],
each within TOL.

usage: check_onnx.py MODEL.onnx DATA_DIR ROWS TOL
"""
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort


def main() -> int:
    model_path, data, rows, tol = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
    model = onnx.load(str(model_path))
    onnx.checker.check_model(model, full_check=True)
    print("onnx.checker: ok")
    sess = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])
    shapes = {i.name: i.shape for i in sess.get_inputs()}
    k, f = shapes["neighbour_nodes"]
    e = shapes["neighbour_edges"][1]

    def load(name, shape):
        return np.fromfile(data / f"{name}.f32", dtype="<f4").reshape(shape)

    node, nn, ne, nm = load("node", (rows, f)), load("neighbour_nodes", (rows, k, f)), load(
        "neighbour_edges", (rows, k, e)), load("neighbour_mask", (rows, k))
    a = sess.get_outputs()[0].shape[0]
    loc, scale = load("loc", (rows, a)), load("scale", (rows, a))
    worst = 0.0
    for r in range(rows):
        action, message, l, s = sess.run(None, {
            "node": node[r], "neighbour_nodes": nn[r], "neighbour_edges": ne[r], "neighbour_mask": nm[r]})
        worst = max(worst, float(np.abs(l - loc[r]).max()), float(np.abs(s - scale[r]).max()),
                    float(np.abs(action - np.tanh(loc[r])).max()))
        if not np.array_equal(message, action[2:]):
            print(f"case {r}: message is not the action's message entries")
            return 1
    print(f"onnxruntime {ort.__version__}: {rows} cases, largest difference {worst:.3e} (tolerance {tol:.0e})")
    return 0 if worst <= tol else 1


if __name__ == "__main__":
    sys.exit(main())
