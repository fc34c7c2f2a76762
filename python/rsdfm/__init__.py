"""RS-DFM: a distributed foundation model for multi-UAV collaborative perception.

The learned networks and task heads live here; every message between UAVs goes through the Rust crate
`rsdfm-codec` (exposed as :mod:`rsdfm.codec`).
"""

__version__ = "0.1.0"
