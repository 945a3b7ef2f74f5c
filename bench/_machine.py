"""The name of the machine a figure was measured on, for the JSON lines of every bench script
(:mod:`cliport.machine`)."""
from cliport.machine import cpu_name, device_name, machine_description

__all__ = ["cpu_name", "device_name", "machine_description"]
