"""The project's own exceptions, each with a message a user can act on."""


class MorphError(Exception):
    """Base class of every error this project raises on purpose."""


class AirframeError(MorphError):
    """An airframe file is missing, malformed, or has a value in the wrong unit."""


class TrimError(MorphError):
    """No level-flight trim exists for the requested target within the limits."""


class SimLinkError(MorphError):
    """A sim-link endpoint or message is unusable."""
