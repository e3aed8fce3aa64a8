"""The one base class of every error the package raises on purpose.

``except RsEstimatorError`` catches them all. Each error that is also a ValueError (a bad
model, configuration, θ, field spec or bag) keeps ValueError as a base, so callers that
catch ValueError keep working. This module imports nothing, so every other module,
``msg_adapters`` included, can use it without an import cycle.
"""


class RsEstimatorError(Exception):
    """Base class of the errors rs_estimator and msg_adapters raise."""


__all__ = ['RsEstimatorError']
