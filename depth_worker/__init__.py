"""Depth worker: a Zenoh queryable running a monocular depth model with ONNX Runtime."""
