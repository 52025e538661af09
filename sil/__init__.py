"""rpod.sil: software-in-the-loop verification of generated flight code.

The generated C controller flies the Python plant through cffi beside the Torch reference and ONNX Runtime:
open-loop equivalence on many states, closed-loop Monte Carlo with identical outcomes, per-call latency
against the 1 ms budget, and a report with plots (`rpod sil`, `rpod pipeline`).

Modules: cbuild (cffi build + cache), controllers (Torch / ONNX Runtime / C adapters), equivalence
(open and closed loop), latency, report, run (run_sil), pipeline (run_pipeline: export -> codegen ->
compile -> SIL -> certify, `rpod pipeline`).  `rpod certify`: certify (certificate.json), netread (ONNX ->
op list), bounds (IBP, CROWN), bnb (branch-and-bound over input splits), fp_error (float32 error of C and
Torch), jacobian (sensitivity), vnnlib (properties), torchnet (Torch execution, gradient attacks),
measure_torch_tanh (the Torch tanh error measurement).
"""
