"""Defer the plotting packages that `import open3d` pulls in for `open3d.visualization.draw_plotly`,
and the NumPy submodules that `import scipy` touches without using.

Open3D's visualization package imports dash and plotly at import time (0.35-0.4 s of the 1.0 s a
command spends importing numpy, scipy and Open3D on 2 cores), although facefit never draws with
plotly. Inside `deferred_plotting_imports()` those packages are placeholder modules; a name taken
from one (`from dash import Dash`, `plotly.graph_objects`) is a proxy that imports the real package
on first use, so draw_plotly still works if anyone calls it. On leaving, the placeholders are taken
out of sys.modules: a later `import dash` gets the real package.

SciPy's array-API layer copies every public name of numpy (`hasattr` on each), which imports
numpy.f2py, numpy.testing and numpy.ma (0.05-0.07 s of CPU of every command, 0.1-0.3 s of wall on a
busy machine); no fit uses them. `defer_numpy_submodules()` puts lazy modules (importlib's
LazyLoader) in their place: each is imported for real on its first attribute access.

SciPy's `xp_capabilities` and `_apply_over_batch` decorators parse the docstring of each of ~300
functions at import time (scipy.special, scipy.ndimage, scipy.linalg, ...) to append a note to it:
0.07-0.1 s of CPU of a fit. Inside `plain_scipy_docstrings()` the docstrings stay as written, without that table.
"""
from __future__ import annotations

import contextlib
import importlib
import importlib.util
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


NUMPY_UNUSED = ("numpy.f2py", "numpy.testing", "numpy.ma")


class _DeferredMa(types.ModuleType):
    """numpy.ma until its first real use. np.median asks `np.ma.isMaskedArray` of every result, which
    would import numpy.ma (10 ms of each process's start); no masked array exists before numpy.ma is
    imported, so that question is answered here, and any other name imports the real module."""

    @classmethod
    def install(cls, numpy) -> None:
        module = cls("numpy.ma")
        module.isMaskedArray = module.isMA = _is_masked_array
        module.is_masked = _is_masked  # np.unique's question
        sys.modules["numpy.ma"] = module
        numpy.ma = module

    def __getattr__(self, attr: str):
        import numpy

        if sys.modules.get("numpy.ma") is self:
            del sys.modules["numpy.ma"]
        real = importlib.import_module("numpy.ma")
        numpy.ma = real
        return getattr(real, attr)


def _is_masked_array(x) -> bool:
    core = sys.modules.get("numpy.ma.core")
    return core is not None and isinstance(x, core.MaskedArray)


def _is_masked(x) -> bool:
    core = sys.modules.get("numpy.ma.core")
    return core is not None and bool(core.is_masked(x))


def defer_numpy_submodules(names: tuple[str, ...] = NUMPY_UNUSED) -> list[str]:
    """Install lazy modules for the numpy submodules `names` not yet imported (see the module
    docstring); returns the names deferred. The lazy module is also numpy's attribute (as an import
    would set it), so numpy's own `__getattr__` does not import it again."""
    import numpy

    deferred = []
    for name in names:
        if name in sys.modules:
            continue
        if name == "numpy.ma":
            _DeferredMa.install(numpy)
            deferred.append(name)
            continue
        spec = importlib.util.find_spec(name)
        if spec is None or spec.loader is None:
            continue
        spec.loader = importlib.util.LazyLoader(spec.loader)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        setattr(numpy, name.rsplit(".", 1)[1], module)
        deferred.append(name)
    return deferred


class _PlainDoc(dict):
    """Stands in for SciPy's numpydoc FunctionDoc in xp_capabilities: keeps the docstring as it is
    (the decorator's appended note goes nowhere) instead of parsing and re-rendering it."""

    def __init__(self, f):
        super().__init__()
        self._doc = getattr(f, "__doc__", None) or ""

    def __missing__(self, key: str) -> list:
        return self.setdefault(key, [])  # a section the decorator appends its note to

    def __str__(self) -> str:
        return "\n" + self._doc  # the decorator drops the first line (the signature)


@contextlib.contextmanager
def plain_scipy_docstrings():
    """While active, SciPy modules imported for the first time keep their functions' docstrings
    unparsed (see the module docstring). Does nothing when SciPy's internals are not as expected."""
    try:
        import scipy._lib._array_api as xa
        import scipy._lib._util as xu
    except ImportError:
        yield
        return
    # xp_capabilities (scipy.special, scipy.ndimage, ...) and _apply_over_batch (scipy.linalg)
    patched = [m for m in (xa, xu) if hasattr(m, "FunctionDoc")]
    real = {m: m.FunctionDoc for m in patched}
    for m in patched:
        m.FunctionDoc = _PlainDoc
    try:
        yield
    finally:
        for m in patched:
            m.FunctionDoc = real[m]


def lazy_exports(package: str, sources: dict[str, tuple[str, ...]]):
    """(__getattr__, __dir__, __all__) for a package whose names ({submodule: (name, ...)}) are imported
    from their submodule on first use (PEP 562): importing the package loads none of them."""
    source_of = {name: module for module, names in sources.items() for name in names}
    exported = [name for names in sources.values() for name in names]
    namespace = sys.modules[package].__dict__

    def __getattr__(name: str):
        if name in source_of:
            value = getattr(importlib.import_module(f"{package}.{source_of[name]}"), name)
            namespace[name] = value
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(exported))

    return __getattr__, __dir__, exported
