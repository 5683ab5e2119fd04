"""The networked runtime: agent loop, clocks, sensors, telemetry, monitor, launcher, router."""
