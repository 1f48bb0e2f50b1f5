"""Slow, obviously-correct NumPy / plain-Python ports that jaxfusion's JAX kernels are tested against."""
