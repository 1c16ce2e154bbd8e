"""The lubrication model: geometry, contact conditions, the transport kernel, the twin state."""
