"""The processes and their edges: archive server and client, coordinator, configuration, CLI."""
