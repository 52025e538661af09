"""rpod.export: Torch policy -> ONNX (onnx_export) and ONNX -> dependency-free C99 (codegen)."""
