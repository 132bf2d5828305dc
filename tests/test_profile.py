"""eval.bench._profile: device time from a profiler trace, checked on hand-built traces with known sums."""
import json

import pytest

from eval.bench import _profile as P


def _meta(pid, name, tid=None, thread=None):
    if thread is None:
        return {"ph": "M", "pid": pid, "name": "process_name", "args": {"name": name}}
    return {"ph": "M", "pid": pid, "tid": tid, "name": "thread_name", "args": {"name": thread}}


def _x(pid, tid, name, ts, dur):
    return {"ph": "X", "pid": pid, "tid": tid, "name": name, "ts": ts, "dur": dur}


def test_kernel_kinds():
    assert P.kernel_kind("sm90_xmma_gemm_bf16bf16_bf16f32") == "matmul"
    assert P.kernel_kind("nvjet_tst_192x192_64x3_2x1_v_bz_coopB_TNT") == "matmul"   # cuBLAS 12.8+ on Hopper
    assert P.kernel_kind("cudnn_generated_fort_native_sdpa_sm90") == "attention"
    assert P.kernel_kind("loop_convert_fusion.3") == "elementwise"   # "convert" is not a convolution
    assert P.kernel_kind("input_reduce_fusion") == "reduction"
    assert P.kernel_kind("transpose.12") == "layout"
    assert P.kernel_kind("while.4") == "other"


def test_device_streams_counted_once():
    gpu, host = 1, 2
    trace = {"traceEvents": [
        _meta(gpu, "/device:GPU:0"), _meta(gpu, "", 7, "Stream #7(Compute)"), _meta(gpu, "", 8, "XLA Ops"),
        _meta(host, "/host:CPU"), _meta(host, "", 1, "python"),
        # two calls: per call a GEMM 100 us, attention 50, an elementwise fusion 30, a reduction 20
        *[_x(gpu, 7, n, t0 + ts, d) for t0 in (0, 1000) for n, ts, d in (
            ("sm90_xmma_gemm_bf16", 0, 100), ("cudnn_generated_fort_native_sdpa", 100, 50),
            ("loop_multiply_fusion", 150, 30), ("input_reduce_fusion", 180, 20))],
        _x(gpu, 8, "fusion.1", 0, 900),            # a derived lane: the same time again
        _x(host, 1, "PjitFunction(step)", 0, 5000),  # host work: not device time
    ]}
    events, source = P.device_events(trace)
    assert source == "device streams" and sum(d for _, d in events) == 400
    kinds, kernels = P.summarize(events, calls=2)
    share = {r["kind"]: r["share"] for r in kinds}
    assert share == pytest.approx({"matmul": 0.5, "attention": 0.25, "elementwise": 0.15, "reduction": 0.1})
    assert kinds[0]["kind"] == "matmul" and kinds[0]["ms_per_call"] == pytest.approx(0.1)
    assert kernels[0] == {"kernel": "sm90_xmma_gemm_bf16", "kind": "matmul", "ms_per_call": pytest.approx(0.1),
                          "share": pytest.approx(0.5), "launches_per_call": 1.0}


def test_cpu_lanes_count_leaves_only():
    """A CPU while thunk encloses its body's kernels; runtime frames and end markers are not kernels."""
    trace = {"traceEvents": [
        _meta(3, "/host:CPU"), _meta(3, "", 5, "tf_XLAPjRtCpuClient/1"), _meta(3, "", 6, "python"),
        _x(3, 5, "ThunkExecutor::Execute", 0, 200),
        _x(3, 5, "while.9", 0, 100), _x(3, 5, "add_fusion", 10, 20), _x(3, 5, "end: add_fusion", 25, 5),
        _x(3, 5, "dot.2", 40, 30), _x(3, 5, "copy.1", 150, 7),
        _x(3, 6, "dot.3", 0, 1000),
    ]}
    events, source = P.device_events(trace)
    assert source == "host XLA threads"
    assert sorted(events) == [("add_fusion", 20.0), ("copy.1", 7.0), ("dot.2", 30.0)]


def test_summarize_rejects_zero_calls():
    with pytest.raises(ValueError, match="calls"):
        P.summarize([("dot", 1.0)], calls=0)


def test_model_bench_profile_writes_tables(tmp_path, capsys):
    from eval.bench import main
    prof = tmp_path / "prof"
    assert main(["model", "--mode", "train", "--presets", "tiny", "--batch", "2", "--train-text-len", "8",
                 "--repeats", "1", "--warmup", "1", "--profile", str(prof), "--profile-calls", "2",
                 "--out", str(tmp_path / "out")]) == 0
    row = json.loads((tmp_path / "out" / "model_train_step.jsonl").read_text().splitlines()[0])
    d = prof / "tiny_b2_auto_remat-off"
    assert row["profile"] == str(d) and row["device_busy_ms"] > 0
    kinds = [json.loads(x) for x in (d / "profile_kinds.jsonl").read_text().splitlines()]
    assert {r["kind"] for r in kinds} >= {"matmul"} and sum(r["share"] for r in kinds) == pytest.approx(1.0)
    assert (d / "profile_kernels.md").exists() and list(d.rglob("perfetto_trace.json.gz"))
    assert main(["model", "--mode", "train", "--presets", "tiny", "--profile-calls", "0"]) == 1
    assert "--profile-calls" in capsys.readouterr().err
