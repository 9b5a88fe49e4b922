"""Ground-station tools: the ``morph-gcs`` command line and the pieces it is built from."""
