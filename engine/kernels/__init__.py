"""Warp-lang kernels with torch autograd wrappers and pure-torch twins."""
