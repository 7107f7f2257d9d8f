"""Where the certificates' generated modules live, and their compilation once per source: each is written to a cache
directory keyed by the hash of its source, so that numba's own cache beside it lets later processes skip the
compilation (``ECBF_CACHE_DIR`` sets the directory; default ``~/.cache/ecbf-safe-control``)."""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
import tempfile

__all__ = ["cache_directory", "compiled_module"]


def cache_directory() -> str:
    """Where the generated modules (and numba's cache beside them) live; a temporary directory if unwritable."""
    directory = os.environ.get("ECBF_CACHE_DIR") or os.path.join(os.path.expanduser("~"), ".cache",
                                                                  "ecbf-safe-control")
    try:
        os.makedirs(directory, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=directory, delete=True)
        probe.close()
        return directory
    except OSError:
        return tempfile.mkdtemp(prefix="ecbf-safe-control-")


_MODULES: dict[str, object] = {}  # per process: generated source hash -> compiled module


def compiled_module(source: str):
    """Import (compiling on first use, or loading numba's cache) the generated module of ``source``."""
    key = hashlib.sha256(source.encode()).hexdigest()[:20]
    if key in _MODULES:
        return _MODULES[key]
    path = os.path.join(cache_directory(), f"certificate_{key}.py")
    if not os.path.exists(path):
        temporary = f"{path}.{os.getpid()}.tmp"
        with open(temporary, "w") as handle:
            handle.write(source)
        os.replace(temporary, path)  # atomic: concurrent processes never import a half-written file
    name = f"_ecbf_certificate_{key}"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    _MODULES[key] = module
    return module


