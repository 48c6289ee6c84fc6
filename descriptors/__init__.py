"""Place recognizers behind one interface (``descriptors.base.Recognizer``) and a registry.

Adding a recognizer = one module defining the class + one entry in ``_REGISTRY`` below.
An entry may carry default options, which is how a paper's variants (MSCD single / multi /
effective layers) get names of their own; options given by the user override them.
Modules are imported only when their recognizer is asked for, so torch-based methods cost
nothing to the others.
"""

from __future__ import annotations

import importlib
from typing import Any

from descriptors.base import Recognizer

# name -> ("module:Class", default options)
_REGISTRY: dict[str, tuple[str, dict[str, Any]]] = {
    "scan-context": ("descriptors.scan_context:ScanContext", {}),
    "scan-context-multi": ("descriptors.scan_context:ScanContext", {"variant": "multi"}),
    "scan-context-effective": ("descriptors.scan_context:ScanContext", {"variant": "effective"}),
    "mscd": ("descriptors.mscd:MSCD", {}),
    "mscd-multi": ("descriptors.mscd:MSCD", {"variant": "multi"}),
    "mscd-single": ("descriptors.mscd:MSCD", {"variant": "single"}),
    "cylindrical-gabor": ("descriptors.cylindrical_gabor:CylindricalGabor", {}),
    # learned (torch): the shipped weights (descriptors/learned/models), or `map train`'s as the `model` option
    "triloc-netvlad": ("descriptors.learned.triloc_netvlad:TriLocNetVLAD", {}),
    "iscat": ("descriptors.learned.iscat:ISCAT", {}),
    "sci-dictionary": ("descriptors.learned.sci_dictionary:SCIDictionary", {}),
}


def recognizer_names() -> list[str]:
    return sorted(_REGISTRY)


def recognizer_class(name: str) -> type:
    if name not in _REGISTRY:
        raise KeyError(f"unknown recognizer '{name}' (available: {', '.join(recognizer_names())})")
    module_name, class_name = _REGISTRY[name][0].split(":")
    return getattr(importlib.import_module(module_name), class_name)


def make_recognizer(name: str, options: dict[str, Any] | None = None) -> Recognizer:
    """Instantiate a registered recognizer; unknown options are rejected by its constructor
    (``TypeError``), invalid values with ``ValueError``."""
    cls = recognizer_class(name)
    return cls(**{**_REGISTRY[name][1], **(options or {})})


def from_state(name: str, state: dict[str, Any]) -> Recognizer:
    """Rebuild a recognizer from its ``state()`` (as stored in a map database). A state
    written before places were levelled (no ``level`` entry) describes unlevelled places, and
    is rebuilt so: the constructor's default would describe new queries another way."""
    import inspect

    if "level" not in state and "level" in inspect.signature(recognizer_class(name)).parameters:
        state = {**state, "level": False}
    return make_recognizer(name, state)
