"""What the two C-interface bindings (:mod:`~mimo_cmp.controllers.mpc.daqp_capi`,
:mod:`~mimo_cmp.controllers.mpc.osqp_capi`) share: the version gate and loading a library's functions.

Each binding declares the C structs of the versions it was written against, so it refuses any other version
with a sentence, and loads the functions it calls with their declared types; anything that fails becomes the
binding's reason for not being used (the backend then calls the package's Python interface).
"""

from __future__ import annotations

import ctypes

__all__ = ["bind_functions", "version_refusal"]


def version_refusal(package, tested):
    """Why ``package``'s installed version is not one a binding declares (a sentence), or ``None`` if it is.

    Parameters
    ----------
    package : str
        The distribution's name (``"daqp"``, ``"osqp"``).
    tested : tuple of str
        Prefixes of the versions whose C structs the binding declares (``("0.11.",)``).
    """
    from importlib.metadata import PackageNotFoundError, version

    try:
        ver = version(package)
    except PackageNotFoundError:
        ver = None
    if ver is None or not any(ver.startswith(p) for p in tested):
        return f"{package} {ver}: its C structs are declared here for {', '.join(tested)}x only"
    return None


def bind_functions(path, table):
    """The shared library at ``path`` with the functions of ``table`` typed.

    Parameters
    ----------
    path : str
        The library (an extension module that exports the C API).
    table : dict
        ``{name: (restype, argtypes)}``.

    Returns
    -------
    ctypes.CDLL

    Raises
    ------
    OSError, AttributeError
        The library does not load, or a function is missing.
    """
    lib = ctypes.CDLL(str(path))
    for name, (res, args) in table.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args
    return lib
