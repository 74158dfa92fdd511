"""Benchmark protocols, one module each: reading results, reading the ground truth from an
output, scoring, writing submission files. ``hodata eval <name>`` and ``hodata.model.evaluate`` use the
registry instead of knowing dataset names.

A protocol module has ``NAME``, ``applies_to(manifest)`` (whether predictions on this output
form a submission), ``write_submission(out_dir, output, keys, joints, verts, has_root)`` and
``run_cli(args)``.
"""

from __future__ import annotations

import importlib

PROTOCOLS = {
    "ho3d": "hodata.protocols.ho3d_challenge",
    "dexycb": "hodata.protocols.dexycb_hpe",
    "oakink": "hodata.protocols.oakink_hmr",
}


def protocol(name: str):
    return importlib.import_module(PROTOCOLS[name])


def for_output(manifest: dict) -> list:
    """The protocols whose submissions can be written from predictions on this output."""
    return [m for m in map(protocol, PROTOCOLS) if m.applies_to(manifest)]
