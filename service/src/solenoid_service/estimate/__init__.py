"""The estimation core: pure numerics from raw V/I samples to position and force.

numpy, scipy and the compiled kernels only; no bus, no Zenoh, no threads, no logging handlers
(DESIGN.md, "Layers of solenoid_service"; tests/architecture/test_layering.py enforces it). Every
function here can be run offline on recorded arrays.
"""
