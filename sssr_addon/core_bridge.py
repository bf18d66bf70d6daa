"""Find the SSSR core and its dependencies, with one clear message when something is missing.

The built extension vendors the core as a subpackage (``<extension>/core``, imported relatively);
in the repository the add-on uses the top-level ``core`` package (installed beside it by ``make``).
The core never imports bpy; this module does not either.
"""
from __future__ import annotations

import importlib
import importlib.util

# Python packages the core needs beyond the standard library, with the reason shown to the user.
DEPENDENCIES = (
    ("numpy", "array maths (Blender bundles it)"),
    ("numba", "the compiled ray-marching and denoiser loops"),
    ("llvmlite", "numba's compiler back end"),
    ("OpenEXR", "reading the passes and writing the result EXRs"),
)


class DependencyError(Exception):
    """A package the core needs is missing; the message is one sentence for the user."""


def check_dependencies() -> None:
    for name, why in DEPENDENCIES:
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise DependencyError(
                f"SSSR needs the Python package '{name}' ({why}), which cannot be imported "
                f"({str(exc).splitlines()[0] if str(exc) else 'not installed'}): install the extension "
                "zip built by 'make extension', which bundles numba, llvmlite and OpenEXR.") from None


def _vendored_name() -> str | None:
    package = __package__ or ""
    if not package:
        return None
    name = f"{package}.core"
    try:
        return name if importlib.util.find_spec(name) is not None else None
    except (ImportError, ValueError):
        return None


def core_package():
    """The core package (vendored copy first, else the repository's), after checking dependencies."""
    check_dependencies()
    name = _vendored_name() or "core"  # the repository's core, installed beside the add-on
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise DependencyError(f"The SSSR core cannot be imported ({exc}); reinstall the extension.") from None


def core_module(sub: str):
    """A core submodule, e.g. core_module('runner') or core_module('io.exr'); import problems become
    DependencyError."""
    pkg = core_package()
    try:
        return importlib.import_module(f"{pkg.__name__}.{sub}")
    except ImportError as exc:
        missing = getattr(exc, "name", None)
        for dep, why in DEPENDENCIES:
            if missing == dep:
                raise DependencyError(f"SSSR needs the Python package '{dep}' ({why}), which is missing: "
                                      "install the extension zip built by 'make extension'.") from None
        raise DependencyError(f"Part of the SSSR core is missing ({exc}); reinstall the extension.") from None


_EXPECTED_CACHE: dict = {}


def expected_for_preset(name: str) -> dict | None:
    """The accuracy study's error band and time for a preset (cached: the panel redraws often)."""
    if name not in _EXPECTED_CACHE:
        try:
            _EXPECTED_CACHE[name] = core_module("expectations").expected_for_preset(name)
        except Exception:  # the panel must draw even without the study data
            _EXPECTED_CACHE[name] = None
    return _EXPECTED_CACHE[name]


def presets() -> dict:
    """Preset name -> overrides; importing core.config needs no third-party package."""
    try:
        name = _vendored_name() or "core"
        return dict(importlib.import_module(f"{name}.config").PRESETS)
    except Exception:
        return {"fast": {}, "balanced": {}, "high": {}, "reference": {}}


def config_module():
    """core.config, or None where even it cannot be imported (the panel must still draw)."""
    try:
        return importlib.import_module(f"{_vendored_name() or 'core'}.config")
    except Exception:
        return None


def setting(name: str) -> dict:
    """One setting's default, range, choices and doc from core.config.describe() (the add-on's
    properties take theirs from here, so the two never disagree)."""
    cfg = config_module()
    if cfg is not None:
        for row in cfg.describe():
            if row["name"] == name:
                return row
    return {"name": name, "default": None, "range": [None, None], "choices": [], "doc": ""}


def preset_items() -> list[tuple[str, str, str]]:
    """(identifier, label, description) of every preset, for an EnumProperty."""
    cfg = config_module()
    names = list(cfg.PRESETS) if cfg is not None else ["fast", "balanced", "high", "reference"]
    docs = getattr(cfg, "PRESET_DOCS", {}) if cfg is not None else {}
    return [(n, n.capitalize(), docs.get(n, "")) for n in names]


def default_config() -> dict:
    """Default value of every setting (for the add-on's property defaults)."""
    try:
        name = _vendored_name() or "core"
        cfg = importlib.import_module(f"{name}.config")
        return cfg.SSSRConfig().to_dict()
    except Exception:
        return {"samples_per_quad": 1, "roughness_threshold": 0.45, "temporal_enabled": True}
