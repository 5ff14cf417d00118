"""The floor: what the network's arithmetic costs, and how close onnxruntime comes to this CPU's speed on
the same matrix products.

``network_cost`` walks the ONNX graph with onnx's shape inference at batch 1 and counts the
multiply-accumulates (MACs) of its matrix products: Conv (and its quantised forms), Gemm and MatMul.
FLOPs = 2 x MACs; element-wise operators, pooling, resizes and biases are not counted. Parameters are the
elements of the initializers other than int32 / int64 ones (shapes and indices). Each counted node has an
im2col-equivalent GEMM ``(batch, M, K, N)``: a Conv with weights (C_out, C_in/g, kh, kw) and output
(B, C_out, H, W) is ``B g`` products of a (C_out/g, C_in/g kh kw) by a (C_in/g kh kw, H W) matrix.

``gemm_twin`` builds one ONNX graph holding one MatMul per counted node, of that node's GEMM shape and
dtype (``(batch, N, K) @ (batch, K, M)``, the constant side an initializer as onnxruntime prepacks it),
inputs and outputs bound once. ``run_floor`` times the network and its twin with the same threads and
options in interleaved blocks: the twin's time is the floor the network's arithmetic sets at the GEMM
speed onnxruntime reaches on these shapes, and ``efficiency`` = twin time / network time = (network
FLOPs / inference time) / (twin FLOPs / twin time). One large square GEMM gives the CPU's practical peak.
``op_profile`` reads onnxruntime's own profile (per operator of the optimised graph) to show where the
inference time goes.

The onnx package (the train extra) is imported inside these functions only; without it ``lyrn bench``
says that the floor needs it.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from lyrn_runtime.interleave import InterleaveConfig, interleaved, pct_ms, ratio

#: op type -> (input index of the left operand, of the weights / right operand)
MATRIX_OPS = {
    "Conv": (0, 1),
    "ConvInteger": (0, 1),
    "QLinearConv": (0, 3),
    "Gemm": (0, 1),
    "MatMul": (0, 1),
    "MatMulInteger": (0, 1),
    "QLinearMatMul": (0, 3),
}
#: onnxruntime profile op names of the optimised graph -> group in the profile summary
PROFILE_GROUPS = {
    "Conv": "conv", "FusedConv": "conv", "NhwcFusedConv": "conv", "QLinearConv": "conv",
    "ConvInteger": "conv", "MatMul": "matmul", "FusedMatMul": "matmul", "Gemm": "matmul",
    "FusedGemm": "matmul", "MatMulInteger": "matmul", "QLinearMatMul": "matmul",
    "ReorderInput": "layout", "ReorderOutput": "layout", "Transpose": "layout",
}
_NUMPY_DTYPES = {1: np.float32, 11: np.float64}  # onnx TensorProto element types the twin can hold


@dataclass(frozen=True)
class FloorConfig:
    """Sizes of the floor measurement (``run_floor``)."""

    runs: int = 200  # network runs timed, and as many GEMM-twin and peak-GEMM runs
    blocks: int = 20  # interleaved blocks the runs are split into
    peak_size: int = 512  # side of the square float32 GEMM timed as the CPU's practical peak
    profile_runs: int = 100  # profiled network runs (0: no profile)

    def __post_init__(self):
        for name, v, lo in (("runs", self.runs, 2), ("blocks", self.blocks, 2),
                            ("peak_size", self.peak_size, 16), ("profile_runs", self.profile_runs, 0)):
            if v < lo:
                raise ValueError(f"{name} must be >= {lo}, got {v}")


@dataclass(frozen=True)
class Product:
    """One counted node: its name and op type, MACs, im2col-equivalent GEMM (batch, M, K, N) and the
    onnx element type of its operands."""

    name: str
    op: str
    macs: int
    gemm: tuple[int, int, int, int]
    elem_type: int


def _dims(vi) -> list[int | None]:
    return [d.dim_value if d.HasField("dim_value") else None for d in vi.type.tensor_type.shape.dim]


def _known(shape):
    """The shape with unknown dims as 1 (after inference at batch 1 they are batch dims), and whether
    any was unknown."""
    return [1 if d is None else int(d) for d in shape], any(d is None for d in shape)


def _product(node, shapes: dict, types: dict) -> tuple[Product | None, bool]:
    a_i, b_i = MATRIX_OPS[node.op_type]
    if len(node.input) <= b_i or node.input[a_i] not in shapes or node.input[b_i] not in shapes \
            or node.output[0] not in shapes:
        return None, True
    a, ua = _known(shapes[node.input[a_i]])
    b, ub = _known(shapes[node.input[b_i]])
    y, uy = _known(shapes[node.output[0]])
    guessed = ua or ub or uy
    if node.op_type in ("Conv", "ConvInteger", "QLinearConv"):
        group = next((att.i for att in node.attribute if att.name == "group"), 1)
        c_out, k = b[0], int(np.prod(b[1:]))
        n = int(np.prod(y[2:]))
        gemm = (y[0] * group, c_out // group, k, n)
    elif node.op_type == "Gemm":
        trans_a = next((att.i for att in node.attribute if att.name == "transA"), 0)
        trans_b = next((att.i for att in node.attribute if att.name == "transB"), 0)
        m, k = (a[1], a[0]) if trans_a else (a[0], a[1])
        n = b[0] if trans_b else b[1]
        gemm = (1, m, k, n)
    else:  # MatMul: numpy broadcasting over the leading dims; 1-D operands promoted
        a2, b2 = ([1] + a if len(a) == 1 else a), (b + [1] if len(b) == 1 else b)
        batch = int(np.prod(np.broadcast_shapes(tuple(a2[:-2]), tuple(b2[:-2])), dtype=np.int64))
        gemm = (batch, a2[-2], a2[-1], b2[-1])
    macs = int(np.prod(gemm, dtype=np.int64))
    return Product(node.name, node.op_type, macs, tuple(int(g) for g in gemm),
                   types.get(node.input[a_i], 1)), guessed


def network_cost(model) -> dict:
    """FLOPs, MACs and parameters of ``model`` (a path or ONNX bytes) at batch 1, per op type and per
    counted node (``products``: ``Product``s). ``guessed_nodes``: counted nodes with a dim that shape
    inference left unknown, taken as 1. Needs the onnx package."""
    import onnx
    from onnx import shape_inference

    m = onnx.load_model_from_string(model) if isinstance(model, bytes) else onnx.load(os.fspath(model))
    init_names = {t.name for t in m.graph.initializer}
    for i in m.graph.input:
        if i.name not in init_names and i.type.tensor_type.shape.dim:
            i.type.tensor_type.shape.dim[0].dim_value = 1  # the policy's batch
    m = shape_inference.infer_shapes(m, data_prop=True)
    g = m.graph
    shapes, types = {}, {}
    for vi in (*g.input, *g.value_info, *g.output):
        shapes[vi.name], types[vi.name] = _dims(vi), vi.type.tensor_type.elem_type
    for t in g.initializer:
        shapes[t.name], types[t.name] = list(t.dims), t.data_type
    for node in g.node:
        if node.op_type == "Constant":
            for att in node.attribute:
                if att.name == "value":
                    shapes[node.output[0]], types[node.output[0]] = list(att.t.dims), att.t.data_type
    products, guessed, skipped = [], 0, 0
    for node in g.node:
        if node.op_type in MATRIX_OPS:
            p, unknown = _product(node, shapes, types)
            if p is None:
                skipped += 1
                continue
            products.append(p)
            guessed += int(unknown)
    macs_by_op: dict[str, int] = defaultdict(int)
    for p in products:
        macs_by_op[p.op] += p.macs
    params = sum(int(np.prod(t.dims, dtype=np.int64)) for t in g.initializer
                 if t.data_type not in (onnx.TensorProto.INT64, onnx.TensorProto.INT32))
    macs = sum(macs_by_op.values())
    return {
        "flops": 2 * macs,
        "macs": macs,
        "params": params,
        "flops_by_op": {k: 2 * v for k, v in sorted(macs_by_op.items())},
        "counted_nodes": len(products),
        "guessed_nodes": guessed,
        "skipped_nodes": skipped,
        "products": products,
    }


def twin_graph(products, seed: int = 0) -> bytes:
    """An ONNX graph of one MatMul per product: input ``x{i}`` (batch, N, K) times an initializer
    (batch, K, M) ((K, M) when batch is 1), output ``y{i}``. Products of element types other than float32 and
    float64 are timed in float32. Needs the onnx package."""
    import onnx
    from onnx import helper, numpy_helper

    rng = np.random.default_rng(seed)
    nodes, inputs, outputs, inits = [], [], [], []
    for i, p in enumerate(products):
        batch, M, K, N = p.gemm
        dtype = _NUMPY_DTYPES.get(p.elem_type, np.float32)
        elem = onnx.TensorProto.DOUBLE if dtype == np.float64 else onnx.TensorProto.FLOAT
        w = rng.normal(0.0, 0.1, (K, M) if batch == 1 else (batch, K, M)).astype(dtype)
        inits.append(numpy_helper.from_array(w, f"w{i}"))
        inputs.append(helper.make_tensor_value_info(f"x{i}", elem, [batch, N, K]))
        outputs.append(helper.make_tensor_value_info(f"y{i}", elem, [batch, N, M]))
        nodes.append(helper.make_node("MatMul", [f"x{i}", f"w{i}"], [f"y{i}"], name=f"gemm{i}"))
    g = helper.make_graph(nodes, "gemm_twin", inputs, outputs, initializer=inits)
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    return m.SerializeToString()


class BoundGraph:
    """An onnxruntime ``InferenceSession`` of ``model`` (bytes) with random inputs and all outputs in
    buffers bound once; ``run()`` runs it without allocating."""

    def __init__(self, model: bytes, threads: int, options=None, seed: int = 0):
        import onnxruntime as ort

        from lyrn_runtime.policy import make_session_options

        self.sess = ort.InferenceSession(model, make_session_options(threads, options),
                                         providers=["CPUExecutionProvider"])
        rng = np.random.default_rng(seed)
        self.binding = self.sess.io_binding()
        self._keep = []
        for i in self.sess.get_inputs():
            x = rng.normal(0.0, 1.0, i.shape).astype(_np_type(i.type))
            self.binding.bind_cpu_input(i.name, x)
            self._keep.append(x)
        for o in self.sess.get_outputs():
            y = np.empty(o.shape, _np_type(o.type))
            self.binding.bind_output(o.name, "cpu", 0, y.dtype, y.shape, y.ctypes.data)
            self._keep.append(y)

    def run(self) -> None:
        self.sess.run_with_iobinding(self.binding)


def _np_type(ort_type: str):
    return {"tensor(float)": np.float32, "tensor(double)": np.float64}[ort_type]


def peak_graph(n: int) -> bytes:
    """One float32 (n, n) @ (n, n) MatMul, the constant side an initializer."""
    return twin_graph([Product("peak", "MatMul", n ** 3, (1, n, n, n), 1)])


def op_profile(sess_factory, feeds: dict, runs: int) -> dict:
    """onnxruntime's profile of ``runs`` runs of ``feeds``: per operator of the optimised graph, nodes and
    kernel time per run; ``groups`` (conv, matmul, layout, other) and the median ``model_run`` (the
    profiler's own overhead included). ``sess_factory(so)`` builds the ``InferenceSession`` from
    ``SessionOptions`` with profiling switched on."""
    with tempfile.TemporaryDirectory() as d:
        sess = sess_factory(os.path.join(d, "profile"))
        for _ in range(runs):
            sess.run(None, feeds)
        path = sess.end_profiling()
        with open(path) as f:
            events = json.load(f)
    kernel = [e for e in events if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")]
    model_run = [e["dur"] for e in events if e.get("cat") == "Session" and e["name"] == "model_run"]
    by_op: dict[str, dict] = defaultdict(lambda: {"nodes": 0, "ms": 0.0})
    for e in kernel:
        op = e["args"]["op_name"]
        by_op[op]["nodes"] += 1
        by_op[op]["ms"] += e["dur"] * 1e-3  # the profile's durations are in microseconds
    n = max(len(model_run), 1)
    by_op = {k: {"nodes": v["nodes"] // n, "ms": v["ms"] / n}
             for k, v in sorted(by_op.items(), key=lambda kv: -kv[1]["ms"])}
    groups: dict[str, dict] = defaultdict(lambda: {"nodes": 0, "ms": 0.0})
    for k, v in by_op.items():
        grp = groups[PROFILE_GROUPS.get(k, "other")]
        grp["nodes"] += v["nodes"]
        grp["ms"] += v["ms"]
    return {
        "runs": len(model_run),
        "model_run_ms_p50": float(np.median(model_run)) * 1e-3 if model_run else float("nan"),
        "kernels_ms": sum(v["ms"] for v in by_op.values()),
        "groups": dict(groups),
        "by_op": by_op,
    }


def run_floor(policy, model_bytes: bytes, rgb: np.ndarray, q: np.ndarray, threads: int,
              cfg: FloorConfig = FloorConfig()) -> dict:
    """The floor of ``policy``'s network (``model_bytes``, opened with ``threads`` threads and the
    policy's ``ort_options``): cost, GEMM twin and peak timed interleaved with ``policy.infer(rgb, q)``,
    the efficiency, and onnxruntime's per-operator profile."""
    cost = network_cost(model_bytes)
    products = cost.pop("products")
    if not products:
        return {**cost, "threads": threads, "skipped": "floor: the graph has no matrix products"}
    twin = BoundGraph(twin_graph(products), threads, policy.ort_options)
    peak = BoundGraph(peak_graph(cfg.peak_size), threads, policy.ort_options)

    def timed(fn):
        def call(_i: int) -> dict:
            t = time.perf_counter()
            fn()
            return {"t": time.perf_counter() - t}
        return call

    fns = {"network": timed(lambda: policy.infer(rgb, q)), "twin": timed(twin.run), "peak": timed(peak.run)}
    icfg = InterleaveConfig(blocks=cfg.blocks, warmup=2, settle=0.0)
    times, load = interleaved(fns, max(1, cfg.runs // cfg.blocks), icfg)
    net, tw = pct_ms(times["network"]["t"]), pct_ms(times["twin"]["t"])
    peak_ms = pct_ms(times["peak"]["t"])["p50"]
    twin_flops = 2 * sum(p.macs for p in products)
    eff = ratio(times["network"]["t"], times["twin"]["t"], icfg)["p50"]
    res = {
        **cost,
        "threads": threads,
        "inference_ms": net,
        "twin_ms": tw,
        "network_gflops": cost["flops"] / (net["p50"] * 1e-3) / 1e9,
        "twin_gflops": twin_flops / (tw["p50"] * 1e-3) / 1e9,
        "peak_gemm": {"size": cfg.peak_size, "ms": peak_ms,
                      "gflops": 2 * cfg.peak_size ** 3 / (peak_ms * 1e-3) / 1e9},
        "efficiency": eff,
        "load_1min": load,
    }
    if cfg.profile_runs > 0:
        res["profile"] = op_profile(_profiled_factory(model_bytes, threads, policy.ort_options),
                                    _feeds(rgb, q, [i.name for i in policy.session.get_inputs()]),
                                    cfg.profile_runs)
        conv_ms = res["profile"]["groups"].get("conv", {}).get("ms", 0.0)
        conv_flops = sum(v for k, v in cost["flops_by_op"].items() if "Conv" in k)
        res["profile"]["conv_gflops"] = conv_flops / (conv_ms * 1e-3) / 1e9 if conv_ms > 0 else None
    return res


def _feeds(rgb: np.ndarray, q: np.ndarray, inputs=("image", "q")) -> dict:
    """The model's ``inputs`` (a LyRN network: image and q; the pose baseline: image only)."""
    from lyrn_runtime.preprocess import to_network_input

    feeds = {"image": to_network_input(rgb), "q": np.asarray(q, np.float32).reshape(1, 6)}
    return {k: feeds[k] for k in inputs}


def _profiled_factory(model_bytes: bytes, threads: int, options):
    def build(prefix: str):
        import onnxruntime as ort

        from lyrn_runtime.policy import make_session_options

        so = make_session_options(threads, options)
        so.enable_profiling = True
        so.profile_file_prefix = prefix
        return ort.InferenceSession(model_bytes, so, providers=["CPUExecutionProvider"])
    return build


def format_floor(res: dict) -> str:
    """The floor block of the bench table."""
    by_op = ", ".join(f"{k} {v / 1e6:.1f}" for k, v in res["flops_by_op"].items())
    pk, ld = res["peak_gemm"], res["load_1min"]
    lines = [
        f"floor: {res['flops'] / 1e6:.1f} MFLOPs per frame ({by_op}), {res['params'] / 1e6:.3f} M "
        f"parameters, {res['counted_nodes']} matrix products",
        f"{'':24s} {'p50 ms':>9s} {'p99 ms':>9s} {'GFLOP/s':>9s}",
        f"{'network (inference)':24s} {res['inference_ms']['p50']:9.3f} {res['inference_ms']['p99']:9.3f} "
        f"{res['network_gflops']:9.1f}",
        f"{'GEMM twin':24s} {res['twin_ms']['p50']:9.3f} {res['twin_ms']['p99']:9.3f} "
        f"{res['twin_gflops']:9.1f}",
        f"{'GEMM ' + str(pk['size']) + '^3':24s} {pk['ms']:9.3f} {'':9s} {pk['gflops']:9.1f}",
        f"efficiency (twin / network, p50) {res['efficiency']['ratio']:.2f} "
        f"[{res['efficiency']['lo']:.2f}, {res['efficiency']['hi']:.2f}]; "
        f"{res['threads']} threads, load (1 min) {ld['min']:.2f}-{ld['max']:.2f}",
    ]
    if "profile" in res:
        p = res["profile"]
        groups = ", ".join(f"{k} {v['ms']:.2f} ms ({v['nodes']} nodes)"
                           for k, v in sorted(p["groups"].items(), key=lambda kv: -kv[1]["ms"]))
        conv = f"; conv kernels {p['conv_gflops']:.1f} GFLOP/s" if p.get("conv_gflops") else ""
        lines.append(f"onnxruntime profile ({p['runs']} runs, model_run p50 {p['model_run_ms_p50']:.3f} ms "
                     f"with the profiler): {groups}{conv}")
    return "\n".join(lines)
