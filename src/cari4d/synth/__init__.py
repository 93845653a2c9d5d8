"""Synthetic human-object interaction sequences with exact ground truth (see docs/synthetic.md).

Heavy modules (torch, anny, trimesh, embree) load only when a generator function is called.
"""

from __future__ import annotations


def __getattr__(name):
    if name in ("generate_sequence", "generate_split", "SPLITS", "SynthConfig"):
        from cari4d.synth import generate

        return getattr(generate, name)
    raise AttributeError(name)


__all__ = ["generate_sequence", "generate_split", "SPLITS", "SynthConfig"]
