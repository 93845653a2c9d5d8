"""Geometry kernels: rotations, Procrustes, chamfer, surface sampling, mesh distances, rendering.

Submodules import their heavy dependencies (torch, roma, scipy, warp, embreex) lazily; import the
submodule you need, e.g. ``from cari4d.geometry.render import render``.
"""
