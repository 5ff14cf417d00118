"""What kind of network a lyrn ONNX file holds: the LyRN policy network (``(image, q) -> (ioc, V, u)``) or
the pose baseline (``image -> (conf, keypoints)``, ``lyrn.kind = pose``), read from the metadata without
onnxruntime, so that a tool can pick the policy that runs it (``load_policy``)."""

from __future__ import annotations

from pathlib import Path

KIND_KEY = "lyrn.kind"
LYRN_KIND, POSE_KIND = "lyrn", "pose"  # a model without the key is a LyRN network
POSE_OUTPUTS = ("conf", "keypoints")


def model_kind(path: str | Path) -> str:
    """``"lyrn"`` or ``"pose"`` from the file's ``lyrn.kind`` metadata (a missing key: ``"lyrn"``). A
    missing or unreadable file is the loader's to report: it reads as ``"lyrn"``."""
    from lyrn_runtime.model_meta import read_props

    try:
        props = read_props(Path(path).read_bytes())
    except Exception:  # the policy's loader names the problem
        return LYRN_KIND
    return props.get(KIND_KEY, LYRN_KIND)


def load_policy(path: str | Path, calib=None, **kw):
    """The policy of the model at ``path``: a ``Policy`` for a LyRN network, a ``PbvsPolicy`` (which needs
    ``calib``, the camera's ``Calibration``) for the pose baseline. ``kw`` go to the loader (``threads``,
    ``control``; ``u_source`` only for a LyRN network)."""
    if model_kind(path) == POSE_KIND:
        from lyrn_runtime.model_meta import PolicyLoadError
        from lyrn_runtime.pbvs_policy import PbvsPolicy

        if kw.pop("u_source", "network") != "network":
            raise PolicyLoadError(f"{path} is a pose model: PBVS takes u from the cLf (u_source 'network')")
        return PbvsPolicy.load(path, calib=calib, **kw)
    from lyrn_runtime.policy import Policy

    return Policy.load(path, **kw)
