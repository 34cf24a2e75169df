"""User-facing errors: every one names what is wrong, what was expected and how to fix it."""


class HimemError(Exception):
    """Base class: messages are meant to be read by a person, one line where possible."""


class DataError(HimemError, ValueError):
    """Bad episode or store content (shape, dtype, NaN, missing camera, corrupt file)."""


class ConfigError(HimemError, ValueError):
    """Bad configuration value, unknown preset or flag."""


class StaleCacheError(HimemError, RuntimeError):
    """A derived cache (flow, latents, stats) does not match its inputs."""


class MissingExtraError(HimemError, ImportError):
    """An optional dependency is not installed."""


class SystemLibraryError(HimemError, RuntimeError):
    """A system library is missing or broken (e.g. the EGL/OpenGL stack MuJoCo renders with)."""
