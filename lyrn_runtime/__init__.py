"""lyrn_runtime: the light half of lyrn (numpy, onnxruntime, opencv, click).

Holds the pure math (UR5 kinematics, the symmetry-aware cLf, the control law), the shared image
preprocessing, the ONNX policy and the closed-loop runner. Never imports torch; pybullet only under
``lyrn_runtime.sim``. Importing this package is cheap: submodules are imported on use.
"""

__version__ = "0.1.0"
