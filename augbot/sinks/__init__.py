"""Sinks: consumers at the end of the graph (MCAP logger, MQTT, motor controller).

A sink is an async context manager whose close is idempotent; the runtime closes sinks last,
after every message meant for them has been written.
"""
