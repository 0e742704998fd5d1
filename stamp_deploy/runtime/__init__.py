"""The vehicle runtime: onnxruntime engine, wire message and server (no torch)."""
