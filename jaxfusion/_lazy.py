"""Lazy public names for a package's ``__init__`` (PEP 562), so importing it costs nothing.

``jaxfusion`` and ``jaxfusion.indoor`` re-export names from their modules; imported eagerly
that starts JAX (2-4 s) for anything that touches the package, the CLI's ``--help`` and its
usage errors included, since the help text reads :mod:`jaxfusion.indoor.defaults`.  With
:func:`attach` each name is imported from its module on first access and then bound, so
``from jaxfusion import step`` and ``jaxfusion.step`` work as before.
"""

from __future__ import annotations

import importlib


def attach(package: str, public: dict[str, tuple[str, ...]], modules: tuple[str, ...] = ()):
    """``(__getattr__, __dir__, __all__)`` for package ``package``.

    Args:
        package: the package's name (``__name__``).
        public: module (absolute name) -> the public names it gives.
        modules: the package's submodules, imported on first access as attributes.
    """
    source = {name: module for module, names in public.items() for name in names}
    pkg = importlib.import_module(package)

    def __getattr__(name: str):
        mod = source.get(name)
        if mod is not None:
            value = getattr(importlib.import_module(mod), name)
            setattr(pkg, name, value)  # the next access is a plain attribute
            return value
        if name in modules:
            return importlib.import_module(f"{package}.{name}")
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__():
        return sorted(set(vars(pkg)) | set(source) | set(modules))

    return __getattr__, __dir__, list(source)


__all__ = ["attach"]
