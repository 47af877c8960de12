"""Tools for the tests and benchmarks: a MAVSDK-built test vehicle, the lossy-link benchmark."""
