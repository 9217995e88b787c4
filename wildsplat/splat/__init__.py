"""Gaussian splatting on the CPU: rasterizer, training, export."""
