"""diayn-warp: unsupervised skill discovery (DIAYN) on batched MuJoCo-Warp physics."""

__version__ = "0.1.0"
