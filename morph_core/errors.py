"""The project's own exceptions, each with a message a user can act on.

One type per kind of failure, so a caller catches what it can handle and no more:
a setting that cannot be used (:class:`ConfigurationError`), a target without a
trim (:class:`TrimError`), a learned model a consumer cannot fly
(:class:`ModelUnusableError`), and so on.
"""


class MorphError(Exception):
    """Base class of every error this project raises on purpose."""


class AirframeError(MorphError):
    """An airframe file is missing, malformed, or has a value in the wrong unit."""


class TrimError(MorphError):
    """No level-flight trim exists for the requested target within the limits."""


class SimLinkError(MorphError):
    """A sim-link endpoint or message is unusable."""


class ConfigurationError(MorphError):
    """A setting cannot be used: weights out of range, an unknown option, a controller that is not there."""


class ControllerSpecError(ConfigurationError):
    """A controller spec names no controller: an unknown name, a module that does not import, an object
    that does not implement the controller protocol, or a constructor that raised."""


class ModelUnusableError(MorphError):
    """A learned model is missing, or lacks what its consumer needs (a classifier, two spans, finite values)."""


class MissingExtraError(MorphError):
    """A command needs an optional extra (``learning``: torch; ``plots``: matplotlib) that is not installed."""
