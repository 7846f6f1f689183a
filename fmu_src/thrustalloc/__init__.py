"""thrustalloc: constrained nonlinear thrust allocation with singularity avoidance by SQP
(Johansen, Fossen, Berge). The library knows nothing of FMI or CAN."""

from .allocator import Allocation, Allocator, AllocatorState, Status
from .vessel import Thruster, Vessel, VesselError, Weights, load_vessel

__all__ = [
    "Allocation", "Allocator", "AllocatorState", "Status", "Thruster", "Vessel", "VesselError", "Weights",
    "load_vessel",
]
