"""Warp kernel sources of kdd_warp: one concern per module, no torch imports.

Installed as ``kdd_warp.kernels``; the ops in ``kdd_warp.ops`` launch them.
"""
