"""relay: fan-out of Axis Neuron calculation-data streams to many subscribers."""

__version__ = "0.1.0"
