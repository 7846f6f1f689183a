"""thrustalloc-gateway: the allocator FMU between a DP controller and the thrusters on CAN (see gateway/GATEWAY.md)."""
