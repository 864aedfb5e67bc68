"""Typed errors raised by the core. The CLI turns them into one line; the node into diagnostics."""


class HotflocError(Exception):
    """Base class of every error the core raises on purpose."""


class ConfigError(HotflocError):
    """A configuration file or value is invalid (message names the dotted path)."""


class InputError(HotflocError):
    """An input point cloud, message or dataset is unusable (empty, NaN, wrong fields, ...)."""


class MapDatabaseError(HotflocError):
    """A map database is missing, corrupt, or was built with another model."""


class ModelError(HotflocError):
    """Weights are missing, corrupt, or do not match the model configuration."""


class RegistrationError(HotflocError):
    """Registration could not produce a transform (e.g. no correspondences)."""
