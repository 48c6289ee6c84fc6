"""Place recognizers behind one interface (``descriptors.base.Recognizer``) and a registry.

Adding a recognizer = one module defining the class + one entry in ``_REGISTRY`` below.
Modules are imported only when their recognizer is asked for, so torch-based methods cost
nothing to the others.
"""

from __future__ import annotations

import importlib
from typing import Any

from descriptors.base import Recognizer

_REGISTRY: dict[str, str] = {
    "scan-context": "descriptors.scan_context:ScanContext",
}


def recognizer_names() -> list[str]:
    return sorted(_REGISTRY)


def make_recognizer(name: str, options: dict[str, Any] | None = None) -> Recognizer:
    """Instantiate a registered recognizer; unknown options are rejected by its constructor."""
    if name not in _REGISTRY:
        raise KeyError(f"unknown recognizer '{name}' (available: {', '.join(recognizer_names())})")
    module_name, class_name = _REGISTRY[name].split(":")
    cls = getattr(importlib.import_module(module_name), class_name)
    return cls(**(options or {}))
