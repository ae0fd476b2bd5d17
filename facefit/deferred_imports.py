"""Defer the plotting packages that `import open3d` pulls in for `open3d.visualization.draw_plotly`.

Open3D's visualization package imports dash and plotly at import time (0.35-0.4 s of the 1.0 s a
command spends importing numpy, scipy and Open3D on 2 cores), although facefit never draws with
plotly. Inside `deferred_plotting_imports()` those packages are placeholder modules; a name taken
from one (`from dash import Dash`, `plotly.graph_objects`) is a proxy that imports the real package
on first use, so draw_plotly still works if anyone calls it. On leaving, the placeholders are taken
out of sys.modules: a later `import dash` gets the real package.
"""
from __future__ import annotations

import contextlib
import importlib
import sys
import types

DEFERRED = ("dash", "plotly", "plotly.graph_objects")


class _Placeholder(types.ModuleType):
    """Stands in for a module in sys.modules; its attributes are proxies into the real module."""

    def __getattr__(self, attr: str):
        if attr.startswith("__"):
            raise AttributeError(attr)
        return _Proxy(self.__name__, attr)


def _real_module(name: str):
    for n in DEFERRED:  # the real package must load with its real submodules
        if isinstance(sys.modules.get(n), _Placeholder):
            del sys.modules[n]
    return importlib.import_module(name)


class _Proxy:
    """`getattr(module, attr)` of a deferred module, resolved on first call or attribute access."""

    def __init__(self, module: str, attr: str):
        self._where = (module, attr)

    def _target(self):
        module, attr = self._where
        real = _real_module(module)
        try:
            return getattr(real, attr)
        except AttributeError:  # a submodule not imported by its package (plotly.graph_objects)
            return importlib.import_module(f"{module}.{attr}")

    def __call__(self, *args, **kwargs):
        return self._target()(*args, **kwargs)

    def __getattr__(self, name: str):
        return getattr(self._target(), name)


@contextlib.contextmanager
def deferred_plotting_imports():
    """While active, importing open3d does not load dash or plotly (see the module docstring)."""
    placed = [n for n in DEFERRED if n not in sys.modules]
    for n in placed:
        sys.modules[n] = _Placeholder(n)
    try:
        yield
    finally:
        for n in placed:
            if isinstance(sys.modules.get(n), _Placeholder):
                del sys.modules[n]
