"""The GCS side: transports, the MAVLink microservices, and telemetry."""
