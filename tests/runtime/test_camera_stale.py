from lyrn_runtime.camera import StaleFrameDetector, is_stale


def test_future_stamped_frame_is_stale():
    """A frame stamped ahead of the loop's clock (e.g. cached from a previous episode) is not trusted."""
    assert is_stale(5.0, 0.02, 0.1)
    assert not is_stale(0.0, 0.05, 0.1)
    d = StaleFrameDetector(0.1)
    assert d.update(object(), 5.0) and d.stale(0.0)
