"""The ground station: a small retrying MAVLink client, its commands, mission files and tlogs."""
