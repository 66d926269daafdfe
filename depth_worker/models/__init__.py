"""Data package: the project's checked-in ONNX test model (built by depth_worker.testmodel; not a depth estimator).

A package so that wheels carry the .onnx file through the `*.onnx` package-data rule.
"""
