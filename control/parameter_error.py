"""The one error every model of the vehicle and its numerics raises for a bad parameter."""


class ParameterError(ValueError):
    """A parameter is non-finite or out of its physical range; the message names it."""
