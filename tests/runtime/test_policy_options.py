"""onnxruntime options of the policy (``OrtOptions``): the SessionOptions they make, thread pinning, and the
three ways of feeding the network giving the same outputs."""

import numpy as np
import pytest

from lyrn_runtime.policy import Feed, OrtOptions, Policy, make_session_options, thread_affinities
from lyrn_runtime.preprocess import to_network_input


def test_options_map_to_onnxruntime_entries():
    so = make_session_options(2)
    assert so.get_session_config_entry("session.intra_op.allow_spinning") == "1"
    assert so.enable_mem_pattern and so.intra_op_num_threads == 2 and so.inter_op_num_threads == 1
    so = make_session_options(2, OrtOptions(spinning=False, mem_pattern=False, block_base=4, parallel=True))
    assert so.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert so.get_session_config_entry("session.dynamic_block_base") == "4"
    assert not so.enable_mem_pattern and so.inter_op_num_threads == 2
    so = make_session_options(2, OrtOptions(spin_us=200, spin_backoff=8, stop_spinning=True))
    assert so.get_session_config_entry("session.intra_op.spin_duration_us") == "200"
    assert so.get_session_config_entry("session.intra_op.spin_backoff_max") == "8"
    assert so.get_session_config_entry("session.force_spinning_stop") == "1"
    for bad, msg in ((dict(spin_us=-2), "spin_us"), (dict(spin_backoff=3), "power of two")):
        with pytest.raises(ValueError, match=msg):
            OrtOptions(**bad)
    with pytest.raises(ValueError, match="threads"):
        make_session_options(0)
    with pytest.raises(ValueError, match="block_base"):
        OrtOptions(block_base=-1)
    assert OrtOptions(feed="binding").feed is Feed.BINDING


def test_thread_affinities_leave_the_callers_cpu():
    assert thread_affinities(1, cpus=[0, 1]) == ""
    assert thread_affinities(2, cpus=[0, 1]) == "2"  # onnxruntime counts processors from 1
    assert thread_affinities(3, cpus=[4, 5, 6]) == "6;7"
    with pytest.raises(ValueError, match="cannot pin 3 threads"):
        thread_affinities(3, cpus=[0, 1])


def test_to_network_input_into_a_buffer_is_identical():
    x = np.random.default_rng(0).integers(0, 256, (2, 16, 16, 3), dtype=np.uint8)
    buf = np.empty((2, 3, 16, 16), np.float32)
    assert to_network_input(x, out=buf) is buf
    np.testing.assert_array_equal(buf, to_network_input(x))


def test_every_feed_gives_the_same_outputs(tmp_path):
    from _onnx_graphs import conv_policy_model_bytes

    path = tmp_path / "conv.onnx"
    path.write_bytes(conv_policy_model_bytes())
    pols = {f: Policy.load(path, threads=1, ort_options=OrtOptions(feed=f)) for f in Feed}
    rng = np.random.default_rng(0)
    frames = [(rng.integers(0, 256, (32, 32, 3), dtype=np.uint8), rng.uniform(-1, 1, 6)) for _ in range(2)]
    first = {f: p.infer(*frames[0]) for f, p in pols.items()}
    second = {f: p.infer(*frames[1]) for f, p in pols.items()}
    for f in Feed:  # equal across feeds, and a later frame does not rewrite an earlier result
        for got, ref in ((first[f], first[Feed.RUN]), (second[f], second[Feed.RUN])):
            for a, b in zip(got, ref, strict=True):
                np.testing.assert_array_equal(a, b)
    assert not np.array_equal(first[Feed.BINDING][1], second[Feed.BINDING][1])
