"""The runtime: messages, the bus, the service base, recording, replay, launch, status and the custodian.
It imports no domain code (DEVELOPERS.md "Layers"; tests/test_layers.py checks)."""
