"""XFeat on the CPU: its network under torch, ONNX Runtime and OpenVINO, and the whole extractor.

    python bench/xfeat_runtime.py --out bench/results/xfeat_runtime [--sizes 512 384 320] [--runs 20]

The network is exported once per input size (torch.onnx.export, opset 17, fixed shape: XFeat's unfold
does not export with dynamic sides) into a temporary folder. Every runtime runs the same LM-O crops,
interleaved run by run so that a disturbance hits all alike; p50 and p90 per runtime and size, and the
largest output deviation from torch. OpenVINO runs with f32 inference precision (its default on an AMX
CPU is bf16, which deviates by up to 0.25). Runtimes that are not installed are skipped and listed.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from common import default_root, lmo_sequences, machine_info, write_results

from onepose.core.geometry import crop, object_crop_box
from onepose.evaluation.viz import markdown_table
from onepose.features.extractors import FeatureConfig, load_extractor


def lmo_crops(size: int, count: int) -> list[np.ndarray]:
    seq = lmo_sequences(default_root(), 5)[1]
    picks = np.linspace(0, len(seq) - 1, count).round().astype(int)
    return [
        crop(seq.load_image(i), seq.K[i], object_crop_box(seq.K[i], seq.T_cam_obj[i], seq.box), (size, size))[
            0
        ]
        for i in picks
    ]


def runtimes(net: torch.nn.Module, size: int, folder: Path, threads: int) -> tuple[dict, list[str]]:
    """name -> callable(image batch as float32 numpy) -> list of outputs as numpy."""
    found: dict = {}
    missing = []

    @torch.inference_mode()
    def run_torch(x: np.ndarray) -> list[np.ndarray]:
        return [o.numpy() for o in net(torch.from_numpy(x))]

    found["torch"] = run_torch
    onnx_path = folder / f"xfeat_{size}.onnx"
    try:
        torch.onnx.export(
            net,
            (torch.zeros(1, 3, size, size),),
            str(onnx_path),
            opset_version=17,
            dynamo=False,
            input_names=["image"],
        )
    except Exception as e:  # no onnx package, or the exporter fails: the ONNX runtimes cannot run
        return found, [f"onnxruntime, openvino (export failed: {type(e).__name__}: {e})"]
    try:
        import onnxruntime

        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        session = onnxruntime.InferenceSession(str(onnx_path), options, providers=["CPUExecutionProvider"])
        found["onnxruntime"] = lambda x: session.run(None, {"image": x})
    except ImportError:
        missing.append("onnxruntime")
    try:
        import openvino

        core = openvino.Core()
        compiled = core.compile_model(
            str(onnx_path),
            "CPU",
            {"INFERENCE_PRECISION_HINT": "f32", "INFERENCE_NUM_THREADS": str(threads)},
        )
        found["openvino f32"] = lambda x: [compiled(x)[o] for o in compiled.outputs]
    except ImportError:
        missing.append("openvino")
    return found, missing


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("bench/results/xfeat_runtime"))
    parser.add_argument("--sizes", type=int, nargs="*", default=[512, 384, 320])
    parser.add_argument("--runs", type=int, default=20)
    args = parser.parse_args()
    threads = torch.get_num_threads()
    extractor = load_extractor(FeatureConfig())
    net = extractor.model.net.eval()
    rows, missing = [], set()
    with tempfile.TemporaryDirectory() as tmp:
        for size in args.sizes:
            images = lmo_crops(size, args.runs)
            inputs = [np.ascontiguousarray(im.transpose(2, 0, 1)[None], np.float32) for im in images]
            found, absent = runtimes(net, size, Path(tmp), threads)
            missing.update(absent)
            whole = "whole extractor (torch network)"
            times: dict[str, list[float]] = {name: [] for name in [*found, whole]}
            deviation = dict.fromkeys(found, 0.0)
            extractor(images[0])  # warm-up
            for fn in found.values():
                fn(inputs[0])
            for image, x in zip(images, inputs, strict=True):
                reference = None
                for name, fn in found.items():
                    t0 = time.perf_counter()
                    outputs = fn(x)
                    times[name].append(time.perf_counter() - t0)
                    reference = outputs if reference is None else reference
                    deviation[name] = max(
                        deviation[name],
                        *(float(np.abs(o - r).max()) for o, r in zip(outputs, reference, strict=True)),
                    )
                t0 = time.perf_counter()
                extractor(image)
                times[whole].append(time.perf_counter() - t0)
            for name, t in times.items():
                ms = np.array(t) * 1000
                rows.append(
                    {
                        "size": size,
                        "runtime": name,
                        "p50 ms": float(np.median(ms)),
                        "p90 ms": float(np.percentile(ms, 90)),
                        "max deviation from torch": f"{deviation[name]:.1e}" if name in deviation else None,
                    }
                )
    table = markdown_table(rows, list(rows[0]))
    absent = ", ".join(sorted(missing)) or "none"
    note = f"{threads} intra-op threads per runtime; not installed or not exportable: {absent}"
    write_results(
        args.out,
        "results",
        "XFeat network under three CPU runtimes",
        table,
        {"rows": rows},
        machine_info(),
        note,
    )
    print(table)


if __name__ == "__main__":
    main()
