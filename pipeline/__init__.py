"""s2-pipeline: spatial-semantic datasets for S²-Diffusion policies from robot demonstrations."""

__version__ = "0.1.0"
