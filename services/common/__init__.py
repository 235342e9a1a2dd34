"""What every command of the service shares, below its packages: the run configuration and its presets, the
command line's argument helpers and its refusals. Imports nothing of JAX, MuJoCo, Ray or gRPC."""
