"""Export (torch side): fitted pair -> ONNX pack, and torch/ONNX parity for ``stamp verify``."""
