"""The models shipped with lyrn (ONNX files and their model cards), installed as the data package
``lyrn_models``. Read them through ``lyrn_runtime.models`` (``path("lyrn-edge")``, ``lyrn models``)."""
