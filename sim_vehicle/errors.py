"""The one error root of sim_vehicle."""


class SimVehicleError(Exception):
    """Root of every error sim_vehicle raises on purpose."""


class VehicleConfigError(SimVehicleError, ValueError):
    """A configuration value out of range; the message names the option."""
