"""The one registry style of supergf: a registry is a dict from a name to `"module:attribute"`,
loaded only when that name is used (frontends, dataset readers, global heads, matchers, faiss index
kinds), so listing the choices (for the CLI) imports nothing heavy."""

from __future__ import annotations

from importlib import import_module
from typing import Any


def load_entry(entry: str) -> Any:
    """The attribute named by `"package.module:attribute"`."""
    module, attribute = entry.split(":")
    return getattr(import_module(module), attribute)
